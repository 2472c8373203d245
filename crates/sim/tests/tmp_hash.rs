// THROWAWAY bit-identity check (remove before commit).
use std::hash::Hasher;
use unidwm_core::domain::DrivingCommand;

struct Fnv(u64);
impl Fnv {
    fn new() -> Self { Fnv(0xcbf2_9ce4_8422_2325) }
}
impl Hasher for Fnv {
    fn finish(&self) -> u64 { self.0 }
    fn write(&mut self, bytes: &[u8]) {
        for b in bytes { self.0 ^= u64::from(*b); self.0 = self.0.wrapping_mul(0x0100_0000_01b3); }
    }
}
fn fb(h: &mut Fnv, v: &[f32]) { for x in v { h.write(&x.to_bits().to_le_bytes()); } }
fn dbg<T: std::fmt::Debug>(h: &mut Fnv, v: &T) { h.write(format!("{v:?}").as_bytes()); }

#[test]
fn tmp_hash() {
    let mut out = String::new();
    let seeds: Vec<u64> = vec![0, 1, 2, 3, 4, 2_000_000, 2_000_001, 9_300_000];
    for &seed in &seeds {
        let mut h = Fnv::new();
        let s = unidwm_sim::sample(seed, 128, 224).unwrap();
        for im in &s.images { h.write(im.as_raw()); }
        fb(&mut h, &s.depth); fb(&mut h, &s.points); fb(&mut h, &s.ego);
        fb(&mut h, &s.history_poses); fb(&mut h, &s.future);
        dbg(&mut h, &s.command);
        for f in s.sequence.history.iter().chain(std::iter::once(&s.sequence.next)) {
            h.write(&f.rgb); fb(&mut h, &f.depth); fb(&mut h, &f.points); fb(&mut h, &f.cam_to_ref);
        }
        dbg(&mut h, &s.sequence.ego); dbg(&mut h, &s.sequence.history_poses); dbg(&mut h, &s.sequence.future_poses);
        out += &format!("sample {seed}: {:016x}\n", h.finish());
    }
    // Scenes, truth, forced commands.
    for seed in [0u64, 7, 13, 2_000_002, 9_300_001] {
        for cmd in [None, Some(DrivingCommand::Left), Some(DrivingCommand::Straight), Some(DrivingCommand::Right)] {
            let mut h = Fnv::new();
            let w = unidwm_sim::World::new(seed, cmd).unwrap();
            for f in 0..=4 { dbg(&mut h, &w.scene(f).unwrap()); dbg(&mut h, &w.cam_to_world(f).unwrap()); }
            dbg(&mut h, &w.motion());
            let opts = unidwm_sim::SimOptions { height: 48, width: 80, supersample: 2, command: cmd };
            let g = unidwm_sim::generate(seed, &opts).unwrap();
            dbg(&mut h, &g);
            let t = unidwm_sim::Truth::new(seed, cmd).unwrap();
            dbg(&mut h, &t.ego());
            for k in 0..12 { dbg(&mut h, &t.tracks(0.4 * k as f64)); }
            dbg(&mut h, &t.reference(0.1, 40).ok());
            for p in [[0.0, 0.0], [5.0, 1.0], [12.0, -3.0], [30.0, 4.0]] {
                dbg(&mut h, &(t.surface(p), t.lanes(p), t.in_junction(p), t.progress(p)));
            }
            out += &format!("world {seed} {cmd:?}: {:016x}\n", h.finish());
        }
    }
    let mut h = Fnv::new();
    for seed in 0..3000u64 { dbg(&mut h, &unidwm_sim::generate_motion(seed)); }
    for seed in 5_000_000..5_000_300u64 {
        for cmd in [DrivingCommand::Left, DrivingCommand::Straight, DrivingCommand::Right] {
            dbg(&mut h, &unidwm_sim::generate_motion_with(seed, Some(cmd)).unwrap());
        }
    }
    out += &format!("motions: {:016x}\n", h.finish());
    println!("{out}");
    std::fs::write(std::env::var("TMP_HASH_OUT").unwrap_or("/tmp/sim_hash.txt".into()), out).unwrap();
}
