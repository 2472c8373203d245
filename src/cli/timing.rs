//! The benchmark commands' timer.

use std::time::Instant;

/// What [`timed`] measured: the last output, the median and every time, in seconds.
pub struct Timed<T> {
    pub output: T,
    pub median_s: f64,
    pub times_s: Vec<f64>,
}

/// One warm-up run of `f`, then `iters` (at least 1) timed runs.
pub fn timed<T, E>(iters: usize, mut f: impl FnMut() -> Result<T, E>) -> Result<Timed<T>, E> {
    let mut output = f()?;
    let mut times_s = Vec::with_capacity(iters.max(1));
    for _ in 0..iters.max(1) {
        let start = Instant::now();
        output = f()?;
        times_s.push(start.elapsed().as_secs_f64());
    }
    times_s.sort_by(f64::total_cmp);
    Ok(Timed {
        output,
        median_s: times_s[times_s.len() / 2],
        times_s,
    })
}
