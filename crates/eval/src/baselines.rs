//! Planning baselines from the ego status alone: constant velocity, and the Ego-MLP of the
//! UniDWM paper's planning table (an MLP from the ego status and the command to the 8 future
//! poses).

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{AdamW, Linear, Module, Optimizer, ParamsAdamW};

use unidwm_core::domain::DrivingCommand;
use unidwm_core::error::{Error, Result};
use unidwm_core::rng::Rng;

/// History frames of ego status the baselines read.
pub const HISTORY: usize = 4;
/// Future poses, one every [`INTERVAL_S`] seconds.
pub const POSES: usize = 8;
pub const INTERVAL_S: f32 = 0.5;

/// One training / evaluation sample of the ego-only baselines.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EgoSample {
    /// `(vx, vy, ax, ay)` of each history frame, oldest first, in that frame's ego coordinates
    /// (x forward, y left).
    pub ego: [[f32; 4]; HISTORY],
    pub command: DrivingCommand,
    /// `(x, y, heading)` at 0.5, 1, ..., 4 s, in the last history frame's ego frame.
    pub future: [[f32; 3]; POSES],
}

/// Constant-velocity extrapolation of the last history frame's velocity:
/// `pose_k = (vx t_k, vy t_k, 0)`, `t_k = 0.5 k`, `k = 1..8`.
pub fn constant_velocity(ego: &[[f32; 4]; HISTORY]) -> [[f32; 3]; POSES] {
    let [vx, vy, _, _] = ego[HISTORY - 1];
    std::array::from_fn(|i| {
        let t = INTERVAL_S * (i + 1) as f32;
        [vx * t, vy * t, 0.0]
    })
}

const EGO_FEATURES: usize = 4 * HISTORY;
const INPUTS: usize = EGO_FEATURES + 4;
const OUTPUTS: usize = 3 * POSES;

/// Training hyper-parameters of [`EgoMlp`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EgoMlpOptions {
    pub steps: usize,
    pub batch: usize,
    /// Width of the two hidden layers.
    pub hidden: usize,
    /// Peak learning rate (cosine decay to 1 % of it).
    pub lr: f64,
    pub weight_decay: f64,
}

impl Default for EgoMlpOptions {
    fn default() -> Self {
        Self {
            steps: 4000,
            batch: 256,
            hidden: 128,
            lr: 1e-3,
            weight_decay: 1e-4,
        }
    }
}

/// The Ego-MLP baseline: `[4 x (vx, vy, ax, ay), command one-hot]` (20) -> 128 -> 128 -> 24
/// (8 x (x, y, heading)), ReLU (128 wide by default: on 2 CPU cores a 256-wide step cost about
/// 10x more, and 128 wide x 4000 steps reached a lower held-out ADE than 256 wide x 1500 steps
/// in a quarter of the time); inputs standardised per feature (the one-hot as is), targets
/// centred per output and scaled per axis (x, y, heading); trained with AdamW on the mean
/// squared error of the normalised poses. Deterministic for a seed (weights from
/// [`unidwm_core::rng::Rng`], batches drawn from it).
pub struct EgoMlp {
    layers: [Linear; 3],
    input_mean: Tensor,
    input_std: Tensor,
    output_mean: Tensor,
    output_std: Tensor,
    device: Device,
    /// Mean training loss (normalised units) of each window of 100 steps, in order.
    pub loss_curve: Vec<f32>,
}

fn features(ego: &[[f32; 4]; HISTORY], command: DrivingCommand) -> [f32; INPUTS] {
    let mut v = [0.0; INPUTS];
    for (i, frame) in ego.iter().enumerate() {
        v[4 * i..4 * i + 4].copy_from_slice(frame);
    }
    v[EGO_FEATURES..].copy_from_slice(&command.one_hot());
    v
}

fn mean_std(rows: &[f32], width: usize) -> (Vec<f32>, Vec<f32>) {
    let n = (rows.len() / width) as f64;
    let mut mean = vec![0f64; width];
    let mut sq = vec![0f64; width];
    for row in rows.chunks_exact(width) {
        for (k, &v) in row.iter().enumerate() {
            mean[k] += f64::from(v);
            sq[k] += f64::from(v) * f64::from(v);
        }
    }
    let mean: Vec<f64> = mean.iter().map(|m| m / n).collect();
    let std = sq
        .iter()
        .zip(&mean)
        .map(|(s, m)| ((s / n - m * m).max(0.0).sqrt()) as f32)
        .collect();
    (mean.into_iter().map(|m| m as f32).collect(), std)
}

impl EgoMlp {
    /// Trains on `samples` with the default options for `steps` steps.
    pub fn train(samples: &[EgoSample], seed: u64, steps: usize) -> Result<EgoMlp> {
        Self::train_with(
            samples,
            seed,
            &EgoMlpOptions {
                steps,
                ..EgoMlpOptions::default()
            },
        )
    }

    pub fn train_with(samples: &[EgoSample], seed: u64, opts: &EgoMlpOptions) -> Result<EgoMlp> {
        if samples.is_empty() {
            return Err(Error::invalid("Ego-MLP: no training samples"));
        }
        let device = Device::Cpu;
        let m = samples.len();
        let mut x = Vec::with_capacity(m * INPUTS);
        let mut y = Vec::with_capacity(m * OUTPUTS);
        for s in samples {
            x.extend_from_slice(&features(&s.ego, s.command));
            y.extend(s.future.iter().flatten());
        }
        if x.iter().chain(&y).any(|v| !v.is_finite()) {
            return Err(Error::invalid("Ego-MLP: non-finite training sample"));
        }
        // Input statistics: ego features standardised, the one-hot left as is.
        let (mut in_mean, mut in_std) = mean_std(&x, INPUTS);
        for k in 0..INPUTS {
            if k >= EGO_FEATURES {
                (in_mean[k], in_std[k]) = (0.0, 1.0);
            } else {
                in_std[k] = in_std[k].max(1e-3);
            }
        }
        // Output statistics: per-output mean, per-axis scale (the RMS of the centred values
        // over the 8 poses), so the loss weighs metres equally at every horizon.
        let (out_mean, out_std_each) = mean_std(&y, OUTPUTS);
        let mut out_std = vec![0f32; OUTPUTS];
        for axis in 0..3 {
            let rms = ((0..POSES)
                .map(|k| out_std_each[3 * k + axis].powi(2))
                .sum::<f32>()
                / POSES as f32)
                .sqrt()
                .max(1e-3);
            for k in 0..POSES {
                out_std[3 * k + axis] = rms;
            }
        }
        let row = |v: Vec<f32>, w: usize| Tensor::from_vec(v, (1, w), &device);
        let input_mean = row(in_mean, INPUTS)?;
        let input_std = row(in_std, INPUTS)?;
        let output_mean = row(out_mean, OUTPUTS)?;
        let output_std = row(out_std, OUTPUTS)?;
        let x = Tensor::from_vec(x, (m, INPUTS), &device)?
            .broadcast_sub(&input_mean)?
            .broadcast_div(&input_std)?;
        let y = Tensor::from_vec(y, (m, OUTPUTS), &device)?
            .broadcast_sub(&output_mean)?
            .broadcast_div(&output_std)?;

        let (layers, vars) = Self::init_layers(seed, opts.hidden, &device)?;
        let mut opt = AdamW::new(
            vars,
            ParamsAdamW {
                lr: opts.lr,
                weight_decay: opts.weight_decay,
                ..ParamsAdamW::default()
            },
        )?;
        let mut rng = Rng::for_name(seed, "ego_mlp.batches");
        let batch = opts.batch.clamp(1, m);
        let mut loss_curve = Vec::new();
        let mut window = (0f64, 0usize);
        for step in 0..opts.steps {
            let progress = step as f64 / opts.steps.max(1) as f64;
            let lr =
                opts.lr * (0.01 + 0.99 * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos()));
            opt.set_learning_rate(lr);
            let idx: Vec<u32> = (0..batch)
                .map(|_| (rng.next_u64() % m as u64) as u32)
                .collect();
            let idx = Tensor::from_vec(idx, batch, &device)?;
            let xb = x.index_select(&idx, 0)?;
            let yb = y.index_select(&idx, 0)?;
            let pred = Self::forward_layers(&layers, &xb)?;
            let loss = (pred - yb)?.sqr()?.mean_all()?;
            opt.backward_step(&loss)?;
            window.0 += f64::from(loss.to_scalar::<f32>()?);
            window.1 += 1;
            if window.1 == 100 || step + 1 == opts.steps {
                loss_curve.push((window.0 / window.1 as f64) as f32);
                window = (0.0, 0);
            }
        }
        Ok(EgoMlp {
            layers,
            input_mean,
            input_std,
            output_mean,
            output_std,
            device,
            loss_curve,
        })
    }

    /// Seeded initialisation (Candle's CPU RNG cannot be seeded): weights N(0, 2 / fan_in)
    /// (He), the last layer scaled down, biases zero; with the variables the optimiser trains.
    fn init_layers(seed: u64, hidden: usize, device: &Device) -> Result<([Linear; 3], Vec<Var>)> {
        let mut vars = Vec::new();
        let mut layers = Vec::new();
        for (i, (fan_in, fan_out)) in [(INPUTS, hidden), (hidden, hidden), (hidden, OUTPUTS)]
            .into_iter()
            .enumerate()
        {
            let gain = if i == 2 { 0.1 } else { 1.0 };
            let scale = gain * (2.0 / fan_in as f32).sqrt();
            let w: Vec<f32> = Rng::for_name(seed, &format!("ego_mlp.{i}.weight"))
                .normals(fan_in * fan_out)
                .into_iter()
                .map(|v| v * scale)
                .collect();
            let w = Var::from_tensor(&Tensor::from_vec(w, (fan_out, fan_in), device)?)?;
            let b = Var::zeros(fan_out, DType::F32, device)?;
            layers.push(Linear::new(
                w.as_tensor().clone(),
                Some(b.as_tensor().clone()),
            ));
            vars.push(w);
            vars.push(b);
        }
        let layers: [Linear; 3] = layers.try_into().expect("three layers");
        Ok((layers, vars))
    }

    fn forward_layers(layers: &[Linear; 3], x: &Tensor) -> candle_core::Result<Tensor> {
        let h = layers[0].forward(x)?.relu()?;
        let h = layers[1].forward(&h)?.relu()?;
        layers[2].forward(&h)
    }

    /// The 8 `(x, y, heading)` poses for many inputs at once.
    pub fn predict_batch(
        &self,
        inputs: &[([[f32; 4]; HISTORY], DrivingCommand)],
    ) -> Result<Vec<[[f32; 3]; POSES]>> {
        if inputs.is_empty() {
            return Ok(Vec::new());
        }
        let x: Vec<f32> = inputs
            .iter()
            .flat_map(|(ego, c)| features(ego, *c))
            .collect();
        let x = Tensor::from_vec(x, (inputs.len(), INPUTS), &self.device)?
            .broadcast_sub(&self.input_mean)?
            .broadcast_div(&self.input_std)?;
        let out = Self::forward_layers(&self.layers, &x)?
            .broadcast_mul(&self.output_std)?
            .broadcast_add(&self.output_mean)?;
        let rows = out.to_vec2::<f32>()?;
        Ok(rows
            .into_iter()
            .map(|r| std::array::from_fn(|k| [r[3 * k], r[3 * k + 1], r[3 * k + 2]]))
            .collect())
    }

    /// The 8 `(x, y, heading)` poses for one input.
    pub fn predict(
        &self,
        ego: &[[f32; 4]; HISTORY],
        command: DrivingCommand,
    ) -> Result<[[f32; 3]; POSES]> {
        Ok(self.predict_batch(&[(*ego, command)])?[0])
    }

    /// The mean squared error (normalised units) on `samples`.
    pub fn loss(&self, samples: &[EgoSample]) -> Result<f32> {
        let inputs: Vec<_> = samples.iter().map(|s| (s.ego, s.command)).collect();
        let pred = self.predict_batch(&inputs)?;
        let std = self.output_std.flatten_all()?.to_vec1::<f32>()?;
        let mut sum = 0f64;
        for (p, s) in pred.iter().zip(samples) {
            for (k, (a, b)) in p
                .iter()
                .flatten()
                .zip(s.future.iter().flatten())
                .enumerate()
            {
                sum += f64::from((a - b) / std[k]).powi(2);
            }
        }
        Ok((sum / (samples.len() * OUTPUTS) as f64) as f32)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metrics::PlanningAccumulator;

    /// Constant forward speed plus a command-dependent lateral curve: left bends left, right
    /// bends right, straight / unknown go straight.
    fn synthetic(n: usize, seed: u64) -> Vec<EgoSample> {
        let mut rng = Rng::new(seed);
        (0..n)
            .map(|_| {
                let u = rng.normals(2);
                let v = 8.0 + 3.0 * u[0].clamp(-2.0, 2.0);
                let command = DrivingCommand::ALL[(rng.next_u64() % 4) as usize];
                let side = match command {
                    DrivingCommand::Left => 1.0,
                    DrivingCommand::Right => -1.0,
                    _ => 0.0,
                };
                let curvature = side * (0.03 + 0.01 * u[1].abs());
                let future = std::array::from_fn(|k| {
                    let t = INTERVAL_S * (k + 1) as f32;
                    let s = v * t;
                    [s, 0.5 * curvature * s * s, curvature * s]
                });
                EgoSample {
                    ego: [[v, 0.0, 0.0, 0.0]; HISTORY],
                    command,
                    future,
                }
            })
            .collect()
    }

    #[test]
    fn constant_velocity_extrapolates_the_last_velocity() {
        let mut ego = [[0.0; 4]; HISTORY];
        ego[HISTORY - 1] = [4.0, -1.0, 3.0, 3.0];
        let poses = constant_velocity(&ego);
        assert_eq!(poses[0], [2.0, -0.5, 0.0]);
        assert_eq!(poses[7], [16.0, -4.0, 0.0]);
    }

    #[test]
    fn ego_mlp_fits_a_command_dependent_relation() {
        let train = synthetic(2000, 1);
        let test = synthetic(300, 2);
        let start = std::time::Instant::now();
        let mlp = EgoMlp::train(&train, 0, 600).unwrap();
        eprintln!(
            "Ego-MLP: 600 steps in {:.2} s",
            start.elapsed().as_secs_f64()
        );
        let curve = &mlp.loss_curve;
        assert!(curve.last().unwrap() < &(0.2 * curve[0]), "{curve:?}");
        let (mut mlp_acc, mut cv_acc) = (
            PlanningAccumulator::default(),
            PlanningAccumulator::default(),
        );
        for s in &test {
            mlp_acc.add(&mlp.predict(&s.ego, s.command).unwrap(), &s.future);
            cv_acc.add(&constant_velocity(&s.ego), &s.future);
        }
        let (mlp_ade, _) = mlp_acc.mean();
        let (cv_ade, _) = cv_acc.mean();
        eprintln!("ADE: Ego-MLP {mlp_ade}, constant velocity {cv_ade}; loss {curve:?}");
        assert!(
            mlp_ade < 0.5 * cv_ade,
            "Ego-MLP ADE {mlp_ade} vs constant velocity {cv_ade}"
        );
        assert!(mlp.loss(&test).unwrap().is_finite());
    }

    #[test]
    fn ego_mlp_is_deterministic() {
        let train = synthetic(300, 3);
        let a = EgoMlp::train(&train, 5, 30).unwrap();
        let b = EgoMlp::train(&train, 5, 30).unwrap();
        let s = &train[0];
        assert_eq!(
            a.predict(&s.ego, s.command).unwrap(),
            b.predict(&s.ego, s.command).unwrap()
        );
        assert_eq!(a.loss_curve, b.loss_curve);
    }
}
