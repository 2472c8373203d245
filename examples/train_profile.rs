//! Times the parts of one training step (data, forward, backward) per stage.
use std::time::Instant;

use candle_core::Device;
use unidwm::train::{data, TrainOptions, Trainer};

fn main() -> unidwm::Result<()> {
    let dev = Device::Cpu;
    let batches: Vec<data::Batch> = [2u64, 4, 16]
        .iter()
        .map(|&b| {
            let seeds: Vec<u64> = (100..100 + b).collect();
            let t = Instant::now();
            let batch = data::batch(&seeds, 64, 112, &dev);
            eprintln!("data {b} seqs: {:.2}s", t.elapsed().as_secs_f64());
            batch
        })
        .collect::<unidwm::Result<_>>()?;
    let t = Instant::now();
    let _ = unidwm::sim::sample(5, 64, 112)?;
    eprintln!("one sample: {:.2}s", t.elapsed().as_secs_f64());
    let opts = TrainOptions {
        batch_size: [2, 4, 16],
        stage2_sequences: 16,
        trajectory_batch2: 16,
        trajectory_updates2: 2,
        checkpoint_every: 100,
        ..TrainOptions::small(&std::env::temp_dir().join("unidwm-profile"))
    };
    let mut trainer = Trainer::new(opts, &dev)?;
    // `train_profile [STEPS [FIRST_STAGE [LAST_STAGE]]]`
    let arg = |i: usize, default: usize| {
        std::env::args()
            .nth(i)
            .and_then(|s| s.parse().ok())
            .unwrap_or(default)
    };
    let steps = arg(1, 2);
    let (first, last) = (arg(2, 0), arg(3, 2));
    for (stage, batch) in batches.iter().enumerate().take(last + 1).skip(first) {
        if stage == 1 {
            trainer.calibrate_scaling_factor()?;
        }
        let t = Instant::now();
        let lr = if stage == 0 { 1e-3 } else { 3e-4 };
        let losses = trainer.fit_batch(batch, stage, steps, lr)?;
        eprintln!(
            "stage {stage}: {steps} steps {:.2}s",
            t.elapsed().as_secs_f64()
        );
        for l in losses {
            eprintln!("  {:.4} {:?}", l.total, l.parts);
        }
    }
    Ok(())
}
