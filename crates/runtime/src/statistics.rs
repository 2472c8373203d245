//! Per-request inference statistics, as Triton's statistics extension reports them: what the
//! engine worker records for every request it answers (or drops) and every batch it runs.

use std::collections::BTreeMap;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

/// A count and the total time of what it counts.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Tally {
    pub count: u64,
    pub ns: u64,
}

impl Tally {
    fn add(&mut self, d: Duration) {
        self.count += 1;
        self.ns = self
            .ns
            .saturating_add(d.as_nanos().min(u64::MAX as u128) as u64);
    }
}

/// Triton's `InferStatistics` for the model, and its per-batch-size compute times.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct InferenceStatistics {
    /// Milliseconds since the Unix epoch of the last request answered; 0 before any.
    pub last_inference_ms: u64,
    /// Requests answered successfully (each item of an OIP batch, each session push).
    pub inference_count: u64,
    /// Engine batches run.
    pub execution_count: u64,
    /// Successful requests, queue + compute.
    pub success: Tally,
    /// Requests answered with an error, or dropped because their client had left.
    pub fail: Tally,
    /// Time successful requests waited in the engine queue.
    pub queue: Tally,
    /// Time from a successful request's batch start to its answer.
    pub compute_infer: Tally,
    /// Compute time of whole batches, by batch size.
    pub batches: BTreeMap<u64, Tally>,
}

impl InferenceStatistics {
    /// A request the engine ran: `queue` waiting, then `compute` from its batch's start.
    pub fn record_request(&mut self, ok: bool, queue: Duration, compute: Duration) {
        if ok {
            self.inference_count += 1;
            self.success.add(queue + compute);
            self.queue.add(queue);
            self.compute_infer.add(compute);
        } else {
            self.fail.add(queue + compute);
        }
        self.touch();
    }

    /// A request dropped before it ran, after waiting `queue`.
    pub fn record_dropped(&mut self, queue: Duration) {
        self.fail.add(queue);
        self.touch();
    }

    pub fn record_batch(&mut self, size: usize, compute: Duration) {
        self.execution_count += 1;
        self.batches.entry(size as u64).or_default().add(compute);
    }

    fn touch(&mut self) {
        self.last_inference_ms = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map_or(0, |d| d.as_millis() as u64);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn successes_fill_queue_and_compute_and_failures_only_fail() {
        let mut s = InferenceStatistics::default();
        let ms = Duration::from_millis;
        s.record_request(true, ms(2), ms(10));
        s.record_request(false, ms(1), ms(3));
        s.record_dropped(ms(5));
        s.record_batch(2, ms(10));
        s.record_batch(2, ms(20));
        assert_eq!(s.inference_count, 1);
        assert_eq!(s.execution_count, 2);
        assert_eq!(
            s.success,
            Tally {
                count: 1,
                ns: 12_000_000
            }
        );
        assert_eq!(
            s.queue,
            Tally {
                count: 1,
                ns: 2_000_000
            }
        );
        assert_eq!(
            s.compute_infer,
            Tally {
                count: 1,
                ns: 10_000_000
            }
        );
        assert_eq!(
            s.fail,
            Tally {
                count: 2,
                ns: 9_000_000
            }
        );
        assert_eq!(
            s.batches[&2],
            Tally {
                count: 2,
                ns: 30_000_000
            }
        );
        assert!(s.last_inference_ms > 0);
    }
}
