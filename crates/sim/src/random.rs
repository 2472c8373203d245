//! The seeded random numbers the world is generated from.

/// Seeded uniform numbers for the generators (one named stream each).
pub(crate) struct Rand(unidwm_core::rng::Rng);

impl Rand {
    pub fn new(seed: u64, name: &str) -> Self {
        Self(unidwm_core::rng::Rng::for_name(seed, name))
    }

    /// Uniform in [0, 1).
    pub fn f(&mut self) -> f64 {
        (self.0.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    pub fn range(&mut self, a: f64, b: f64) -> f64 {
        a + (b - a) * self.f()
    }

    pub fn chance(&mut self, p: f64) -> bool {
        self.f() < p
    }

    pub fn below(&mut self, n: usize) -> usize {
        ((self.f() * n as f64) as usize).min(n - 1)
    }
}
