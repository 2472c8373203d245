//! The README's first-run flow: `unidwm sim` writes a sequence, `unidwm serve` (no flags: the
//! embedded trained default) plans on it, and the plan turns the way the command and the road
//! say.

mod server_support;

use std::path::Path;
use std::process::Command;

use serde_json::Value;
use server_support::Server;

/// Writes the sim sequence of `seed` forced to turn `command` into `dir`.
fn sim(seed: u64, command: &str, dir: &Path) -> Value {
    let out = Command::new(env!("CARGO_BIN_EXE_unidwm"))
        .args([
            "sim",
            "--seed",
            &seed.to_string(),
            "--command",
            command,
            "--out",
        ])
        .arg(dir)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_str(&std::fs::read_to_string(dir.join("sequence.json")).unwrap()).unwrap()
}

/// `/v1/plan` on the sequence in `dir` as the README's curl example sends it.
async fn plan(server: &Server, dir: &Path, sequence: &Value) -> Vec<[f64; 3]> {
    let mut form = reqwest::multipart::Form::new();
    for name in sequence["frames"].as_array().unwrap() {
        let name = name.as_str().unwrap();
        let bytes = std::fs::read(dir.join(name)).unwrap();
        form = form.part(
            "frame",
            reqwest::multipart::Part::bytes(bytes).file_name(name.to_string()),
        );
    }
    form = form
        .text("ego", sequence["ego"].to_string())
        .text("command", sequence["command"].as_str().unwrap().to_string());
    let r = reqwest::Client::new()
        .post(server.url("/v1/plan"))
        .multipart(form)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let v: Value = r.json().await.unwrap();
    v["trajectory"]["poses"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| {
            let p = p.as_array().unwrap();
            [0, 1, 2].map(|i| p[i].as_f64().unwrap())
        })
        .collect()
}

/// Issue 6's acceptance check: on held-out sequences forced to turn, the served plan ends
/// turned that way (more than 2 m to the side and 0.3 rad of heading after 4 s).
#[tokio::test]
async fn plans_on_sim_sequences_turn_as_commanded() {
    let server = Server::start(&[]).await;
    // Held-out seeds (training draws from 0..1_000_000).
    for seed in [1_000_001u64, 1_000_002, 1_000_003] {
        for (command, side) in [("left", 1.0), ("right", -1.0)] {
            let dir = tempfile::tempdir().unwrap();
            let sequence = sim(seed, command, dir.path());
            let truth = sequence["future_poses"][7].clone();
            let poses = plan(&server, dir.path(), &sequence).await;
            assert_eq!(poses.len(), 8);
            let [x, y, heading] = poses[7];
            assert!(
                side * y > 2.0 && side * heading > 0.3 && x > 0.0,
                "seed {seed} {command}: planned end pose {:?}, true {truth}",
                poses[7]
            );
        }
    }
}
