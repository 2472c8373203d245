//! TEMPORARY behaviour probe (removed after the refactor).
use candle_core::Device;
use std::hash::{Hash, Hasher};
use unidwm_train::{data, TrainOptions, Trainer};

fn hash_dir(dir: &std::path::Path, out: &mut Vec<String>) {
    let mut entries: Vec<_> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()).collect();
    entries.sort();
    for p in entries {
        if p.is_dir() {
            hash_dir(&p, out);
        } else {
            let bytes = std::fs::read(&p).unwrap();
            let mut h = std::collections::hash_map::DefaultHasher::new();
            if p.extension().is_some_and(|e| e == "json") {
                // state.json has seconds in it
                let s = String::from_utf8_lossy(&bytes);
                let v: serde_json::Value = serde_json::from_str(&s).unwrap();
                let mut v = v;
                if let Some(o) = v.as_object_mut() { o.remove("seconds"); }
                v.to_string().hash(&mut h);
            } else {
                bytes.hash(&mut h);
            }
            out.push(format!("{} {:016x}", p.strip_prefix(dir.ancestors().last().unwrap()).unwrap().display(), h.finish()));
        }
    }
}

#[test]
fn probe() {
    let mut log = Vec::new();
    let dir = tempfile::tempdir().unwrap();
    let opts = TrainOptions {
        steps: [2, 2, 3],
        batch_size: [1, 1, 2],
        geometry_refine_steps: 2,
        frame_refine_steps: 2,
        lr: [2e-3, 1e-3, 1e-3],
        trajectory_updates2: 2,
        frame_draws2: 2,
        frame_sampler_times: 0.5,
        ema_decays: vec![0.05, 0.0],
        checkpoint_every: 2,
        ..TrainOptions::small(dir.path())
    };
    // Interrupted runs: up to stage 1, then resume to the end.
    let mut t = Trainer::new(opts.clone(), &Device::Cpu).unwrap();
    t.run_until(1).unwrap();
    for r in &t.reports { log.push(format!("A {} {} {} {:e} {:e}", r.stage, r.objective, r.steps, r.first_loss, r.last_loss)); }
    let mut t = Trainer::new(TrainOptions { resume: true, ..opts.clone() }, &Device::Cpu).unwrap();
    t.run().unwrap();
    for r in &t.reports { log.push(format!("B {} {} {} {:e} {:e}", r.stage, r.objective, r.steps, r.first_loss, r.last_loss)); }
    let base = dir.path().to_path_buf();
    let mut hashes = Vec::new();
    hash_dir(&base, &mut hashes);
    for h in hashes { log.push(h.replace(&base.display().to_string(), "")); }
    // fit_batch on each stage
    let dir2 = tempfile::tempdir().unwrap();
    let mut t = Trainer::new(TrainOptions { frame_draws2: 1, ..opts.clone() }.clone_out(dir2.path()), &Device::Cpu).unwrap();
    let batch = data::batch(&[11, 12], 64, 112, &Device::Cpu).unwrap();
    for stage in 0..3 {
        if stage == 1 { t.calibrate_scaling_factor().unwrap(); }
        for s in t.fit_batch(&batch, stage, 3, 1e-3).unwrap() {
            log.push(format!("F{stage} {:e} {:?}", s.total, s.parts));
        }
    }
    std::fs::write(std::env::var("PROBE_OUT").unwrap(), log.join("\n") + "\n").unwrap();
}

trait CloneOut { fn clone_out(self, p: &std::path::Path) -> Self; }
impl CloneOut for TrainOptions { fn clone_out(mut self, p: &std::path::Path) -> Self { self.out = p.to_path_buf(); self } }
