//! occ-model: shapes, parameter counts, injected-gradient backward, Adam overfit,
//! checkpoints, and the export IR against a naive interpreter.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers outside #[test] functions

use std::collections::HashMap;
use std::sync::{Arc, Barrier, Mutex};

use occ_model::burn::module::{Module, ModuleVisitor, Param};
use occ_model::burn::optim::GradientsParams;
use occ_model::burn::tensor::{Tensor, TensorData};
use occ_model::{
    Backward, ForecastNet, GradReduce, ModelConfig, ModelError, TrainConfig, Trainer, cpu_device,
    train_device,
};
use occ_onnx::{NetSpec, Op};

const H: usize = 16;
const W: usize = 16;

fn tiny() -> ModelConfig {
    ModelConfig {
        in_channels: 3,
        horizons: 2,
        block_layers: [2, 1, 1, 2, 1],
        block_channels: [4, 4, 8, 8, 8],
        decoder_channels: [8, 4],
        variant: occ_model::Variant::Ours,
        present_prior: Vec::new(),
    }
}

fn train_config(lr: f64, accumulate: usize) -> TrainConfig {
    TrainConfig {
        lr,
        lr_decay_every_epochs: 5,
        lr_decay: 0.1,
        accumulate,
        seed: 7,
    }
}

/// A deterministic pseudo-random sequence in [-1, 1).
fn noise(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

fn sample(c: &ModelConfig) -> Vec<f32> {
    noise(c.in_channels * H * W, 1)
        .into_iter()
        .map(|v| if v > 0.2 { 1.0 } else { 0.0 })
        .collect()
}

/// Every parameter's value (and whether it is trainable), keyed by parameter id.
struct Collect {
    values: Vec<(u64, bool, Vec<f32>)>,
}

impl ModuleVisitor for Collect {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let v = param.val().into_data().try_into_vec::<f32>().unwrap();
        self.values
            .push((param.id.val(), param.is_require_grad(), v));
    }
}

fn params(net: &ForecastNet) -> Vec<(u64, bool, Vec<f32>)> {
    let mut c = Collect { values: Vec::new() };
    net.visit(&mut c);
    c.values
}

/// Gradient of every trainable parameter, keyed by id.
struct Grads<'a> {
    grads: &'a GradientsParams,
    out: HashMap<u64, Vec<f32>>,
}

impl ModuleVisitor for Grads<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = self.grads.get::<D>(param.id) {
            self.out
                .insert(param.id.val(), g.into_data().try_into_vec::<f32>().unwrap());
        }
    }
}

fn grads_of(net: &ForecastNet, grads: &GradientsParams) -> HashMap<u64, Vec<f32>> {
    let mut g = Grads {
        grads,
        out: HashMap::new(),
    };
    net.visit(&mut g);
    g.out
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

#[test]
fn output_shapes_and_input_checks() {
    let c = tiny();
    let net = ForecastNet::new(&c, &cpu_device()).unwrap();
    let x = Tensor::<4>::from_data(
        TensorData::new(noise(2 * 3 * H * W, 3), [2, 3, H, W]),
        &cpu_device(),
    );
    let (occ, cost) = net.forward(x);
    assert_eq!(occ.dims(), [2, 2, H, W]);
    assert_eq!(cost.dims(), [2, 2, H, W]);

    let (occ, cost) = net.infer(&sample(&c), H, W).unwrap();
    assert_eq!((occ.len(), cost.len()), (2 * H * W, 2 * H * W));
    assert!(occ.iter().chain(&cost).all(|v| v.is_finite()));

    // 24 x 16: divisible by 8, not square.
    let (occ, _) = net.infer(&noise(3 * 24 * 16, 4), 24, 16).unwrap();
    assert_eq!(occ.len(), 2 * 24 * 16);

    let err = net.infer(&sample(&c)[1..], H, W).unwrap_err();
    assert!(matches!(err, ModelError::InputLen { .. }), "{err}");
    let err = net.infer(&noise(3 * 12 * 16, 5), 12, 16).unwrap_err();
    assert!(err.to_string().contains("multiples of 8"), "{err}");
}

#[test]
fn parameter_counts() {
    assert_eq!(ModelConfig::reference(540, 7).param_count(), 8_003_470);
    let c = tiny();
    let net = ForecastNet::new(&c, &train_device()).unwrap();
    let all = params(&net);
    let trainable: usize = all.iter().filter(|p| p.1).map(|p| p.2.len()).sum();
    let running: usize = all.iter().filter(|p| !p.1).map(|p| p.2.len()).sum();
    assert_eq!(trainable, c.param_count());
    assert_eq!(running, c.running_stat_count());
    // burn's count includes the running statistics.
    assert_eq!(net.num_params(), c.param_count() + c.running_stat_count());
}

#[test]
fn seeded_initialisation_is_deterministic() {
    let c = tiny();
    let a = params(&ForecastNet::new_seeded(&c, &cpu_device(), 5).unwrap());
    let b = params(&ForecastNet::new_seeded(&c, &train_device(), 5).unwrap());
    let other = params(&ForecastNet::new_seeded(&c, &cpu_device(), 6).unwrap());
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(x.2, y.2);
    }
    assert_ne!(a[0].2, other[0].2);
    // Conv weights are uniform in +-1/sqrt(fan_in): first layer fan-in 3 x 3 x 3.
    let bound = 1.0 / 27f32.sqrt();
    assert!(
        a[0].2.iter().all(|v| v.abs() <= bound) && a[0].2.iter().any(|v| v.abs() > 0.5 * bound)
    );
}

/// The heads start from the data's prior: every horizon's mean occupancy logit at step 0
/// is near logit(OCCUPANCY_PRIOR) (freespace prior for FF), on the cpu network with a
/// sparse binary input like a voxelized sweep, whatever the seed; the cost head near 0.
#[test]
fn heads_start_at_the_data_prior() {
    let (h, w) = (64, 40);
    for (variant, prior) in [
        (occ_model::Variant::Ours, occ_model::OCCUPANCY_PRIOR),
        (occ_model::Variant::Ff, occ_model::FREESPACE_PRIOR),
    ] {
        let c = ModelConfig::cpu(45, 7).with_variant(variant);
        let target = (prior / (1.0 - prior)).ln();
        assert_eq!(occ_model::occupancy_head_bias(variant), target);
        let input: Vec<f32> = noise(45 * h * w, 11)
            .into_iter()
            .map(|v| if v > 0.9 { 1.0 } else { 0.0 })
            .collect();
        for seed in [0, 1, 2] {
            let net = ForecastNet::new_seeded(&c, &cpu_device(), seed).unwrap();
            let (occ, cost) = net.infer(&input, h, w).unwrap();
            for t in 0..7 {
                let plane = &occ[t * h * w..(t + 1) * h * w];
                let mean = plane.iter().sum::<f32>() / plane.len() as f32;
                assert!(
                    (mean - target).abs() < 0.3,
                    "{variant} seed {seed} horizon {t}: mean logit {mean}, prior {target}"
                );
                let max = plane.iter().fold(f32::MIN, |m, &v| m.max(v));
                assert!(
                    max < target + 1.5,
                    "{variant} seed {seed} horizon {t}: max {max}"
                );
            }
            let cost_mean = cost.iter().sum::<f32>() / cost.len() as f32;
            assert!(cost_mean.abs() < 0.3, "cost head starts at {cost_mean}");
        }
    }
}

#[test]
fn injected_gradient_equals_explicit_loss_gradient() {
    let c = tiny();
    let mut trainer = Trainer::new(&c, train_config(1e-3, 4)).unwrap();
    let input = sample(&c);
    let n = 2 * H * W;
    let t_occ = noise(n, 11);
    let t_cost = noise(n, 12);

    // Explicit loss through burn: L = sum((occ - t)^2) / (2 n) + sum((cost - t)^2) / (2 n).
    let net = trainer.net().clone();
    let x = Tensor::<4>::from_data(
        TensorData::new(input.clone(), [1, 3, H, W]),
        &train_device(),
    );
    let (occ, cost) = net.forward(x);
    let target = |t: &[f32]| {
        Tensor::<4>::from_data(TensorData::new(t.to_vec(), [1, 2, H, W]), &train_device())
    };
    let loss = occ
        .sub(target(&t_occ))
        .powi_scalar(2)
        .sum()
        .add(cost.sub(target(&t_cost)).powi_scalar(2).sum())
        .div_scalar(2.0 * n as f32);
    let explicit = GradientsParams::from_grads(loss.backward(), &net);
    let explicit = grads_of(&net, &explicit);

    // Injected: dL/d occ = (occ - t) / n, computed by hand from the trainer's forward.
    let (occ, cost) = trainer.forward(&input, H, W).unwrap();
    let g_occ: Vec<f32> = occ
        .iter()
        .zip(&t_occ)
        .map(|(o, t)| (o - t) / n as f32)
        .collect();
    let g_cost: Vec<f32> = cost
        .iter()
        .zip(&t_cost)
        .map(|(o, t)| (o - t) / n as f32)
        .collect();
    let injected = trainer.param_grads(&g_occ, &g_cost).unwrap();
    let injected = grads_of(trainer.net(), &injected);

    assert_eq!(explicit.len(), injected.len());
    assert!(!explicit.is_empty());
    for (id, e) in &explicit {
        let i = &injected[id];
        let scale = e.iter().fold(1e-3_f32, |m, v| m.max(v.abs()));
        assert!(
            max_abs_diff(e, i) <= 1e-4 * scale,
            "param {id:x}: {}",
            max_abs_diff(e, i)
        );
    }

    // Each forward allows one backward.
    assert!(matches!(
        trainer.backward(&g_occ, &g_cost),
        Err(ModelError::NoForward)
    ));
    trainer.forward(&input, H, W).unwrap();
    let err = trainer.backward(&g_occ[1..], &g_cost).unwrap_err();
    assert!(
        matches!(
            err,
            ModelError::GradLen {
                output: "occupancy_logits",
                ..
            }
        ),
        "{err}"
    );
}

fn mse(out: &[f32], t: &[f32]) -> (f32, Vec<f32>) {
    let n = out.len() as f32;
    let loss = out
        .iter()
        .zip(t)
        .map(|(o, t)| (o - t) * (o - t))
        .sum::<f32>()
        / (2.0 * n);
    (loss, out.iter().zip(t).map(|(o, t)| (o - t) / n).collect())
}

#[test]
fn adam_steps_overfit_one_sample() {
    let c = tiny();
    // lr 5e-2: the occupancy head starts at the data's prior (logit -5.1), far from these
    // targets in [-1, 1], and Adam moves a bias by about lr per step.
    let mut trainer = Trainer::new(&c, train_config(5e-2, 1)).unwrap();
    let input = sample(&c);
    let t_occ = noise(2 * H * W, 21);
    let t_cost = noise(2 * H * W, 22);
    let mut losses = Vec::new();
    for _ in 0..25 {
        let (occ, cost) = trainer.forward(&input, H, W).unwrap();
        let (l1, g1) = mse(&occ, &t_occ);
        let (l2, g2) = mse(&cost, &t_cost);
        losses.push(l1 + l2);
        assert_eq!(trainer.backward(&g1, &g2).unwrap(), Backward::Stepped);
    }
    assert_eq!(trainer.steps(), 25);
    let (first, last) = (losses[0], losses[losses.len() - 1]);
    assert!(last < 0.5 * first, "loss {first} -> {last}: {losses:?}");
}

#[test]
fn accumulation_averages_and_lr_schedule() {
    let c = tiny();
    let input = sample(&c);
    let t = noise(2 * H * W, 31);
    let run = |accumulate: usize, samples: usize| {
        let mut trainer = Trainer::new(&c, train_config(1e-2, accumulate)).unwrap();
        let mut outcome = Vec::new();
        for _ in 0..samples {
            let (occ, cost) = trainer.forward(&input, H, W).unwrap();
            let (_, g1) = mse(&occ, &t);
            let (_, g2) = mse(&cost, &t);
            outcome.push(trainer.backward(&g1, &g2).unwrap());
        }
        (trainer, outcome)
    };
    let (one, _) = run(1, 1);
    let (two, outcome) = run(2, 2);
    assert_eq!(outcome, vec![Backward::Accumulated(1), Backward::Stepped]);
    // The mean of two identical gradients is the gradient: the same Adam step.
    for (a, b) in params(one.net())
        .iter()
        .zip(params(two.net()).iter())
        .filter(|(a, _)| a.1)
    {
        assert!(max_abs_diff(&a.2, &b.2) < 1e-6, "param {:x}", a.0);
    }

    let (mut three, _) = run(3, 1);
    assert_eq!(three.pending(), 1);
    assert!(three.step());
    assert!(!three.step());
    assert_eq!((three.pending(), three.steps()), (0, 1));

    let mut s = Trainer::new(&c, TrainConfig::default()).unwrap();
    for (epoch, lr) in [(0, 5e-4), (4, 5e-4), (5, 5e-5), (14, 5e-6)] {
        s.set_epoch(epoch);
        assert!((s.lr() - lr).abs() < 1e-12, "epoch {epoch}: {}", s.lr());
    }
}

/// Forwarding ahead (the next sample's forward before the last one's backward) ends with
/// the weights, batch-norm statistics and Adam state of the sequential order, as long as
/// `can_forward_ahead` allows it; a dropped forward (a sample without gradients) is skipped.
#[test]
fn forwarding_ahead_trains_exactly_as_the_sequential_order() {
    let c = tiny();
    let accumulate = 3;
    let inputs: Vec<Vec<f32>> = (0..7)
        .map(|k| {
            noise(c.in_channels * H * W, 100 + k)
                .into_iter()
                .map(|v| if v > 0.3 { 1.0 } else { 0.0 })
                .collect()
        })
        .collect();
    // Sample 2 has no gradient (its future never came): forwarded, then dropped.
    let has_grad = |k: usize| k != 2;
    let grad = |k: usize, occ: &[f32], cost: &[f32]| {
        let t = noise(occ.len(), 200 + k as u64);
        (mse(occ, &t).1, mse(cost, &t).1)
    };
    let backward = |t: &mut Trainer, k: usize, occ: &[f32], cost: &[f32]| {
        if has_grad(k) {
            let (g1, g2) = grad(k, occ, cost);
            t.backward(&g1, &g2).unwrap();
        } else {
            assert!(t.drop_oldest());
        }
    };

    let mut sequential = Trainer::new(&c, train_config(1e-2, accumulate)).unwrap();
    for (k, input) in inputs.iter().enumerate() {
        let (occ, cost) = sequential.forward(input, H, W).unwrap();
        backward(&mut sequential, k, &occ, &cost);
    }

    let mut ahead = Trainer::new(&c, train_config(1e-2, accumulate)).unwrap();
    let mut queue = std::collections::VecDeque::new();
    let mut next = 0;
    let mut overlapped = 0;
    while next < inputs.len() || !queue.is_empty() {
        // Forward as far ahead as allowed (at most two in flight, as the stage does).
        while next < inputs.len() && queue.len() < 2 && ahead.can_forward_ahead() {
            overlapped += usize::from(!queue.is_empty());
            queue.push_back((next, ahead.forward(&inputs[next], H, W).unwrap()));
            next += 1;
        }
        assert_eq!(ahead.queued(), queue.len());
        let (k, (occ, cost)) = queue.pop_front().unwrap();
        backward(&mut ahead, k, &occ, &cost);
    }
    assert!(overlapped >= 2, "only {overlapped} forwards went ahead");
    assert_eq!(ahead.steps(), sequential.steps());
    assert_eq!(ahead.pending(), sequential.pending());
    // Every parameter and buffer (batch norm's running statistics included), bit for bit.
    // (in visiting order: the two trainers' parameter ids differ)
    let (a, b) = (params(ahead.net()), params(sequential.net()));
    assert_eq!(a.len(), b.len());
    for (k, (a, b)) in a.iter().zip(&b).enumerate() {
        assert_eq!(a.2, b.2, "parameter {k}");
    }
    // The running statistics, through the inference network that uses them.
    assert_eq!(
        ahead.eval_net().infer(&inputs[0], H, W).unwrap(),
        sequential.eval_net().infer(&inputs[0], H, W).unwrap()
    );
    // A forward ahead across an Adam step is refused: with one sample pending and two more
    // queued, their backwards fill the batch of 3.
    let mut t = Trainer::new(&c, train_config(1e-2, accumulate)).unwrap();
    let (occ, cost) = t.forward(&inputs[0], H, W).unwrap();
    backward(&mut t, 0, &occ, &cost);
    assert!(t.can_forward_ahead());
    t.forward(&inputs[1], H, W).unwrap();
    assert!(t.can_forward_ahead(), "1 pending + 1 queued < 3");
    t.forward(&inputs[3], H, W).unwrap();
    assert!(
        !t.can_forward_ahead(),
        "1 pending + 2 queued fill the batch"
    );
    assert!(t.drop_oldest() && t.drop_oldest() && !t.drop_oldest());
}

/// A forward's two outputs.
type Outputs = (Vec<f32>, Vec<f32>);

/// Backwards on the worker thread ([`Trainer::submit_backward`]), each beside the next
/// forward, end with the weights, statistics and steps of the sequential order; the
/// worker's refusals.
#[test]
fn backwards_on_the_worker_train_exactly_as_the_sequential_order() {
    let c = tiny();
    let accumulate = 4;
    let inputs: Vec<Vec<f32>> = (0..10)
        .map(|k| noise(c.in_channels * H * W, 300 + k))
        .collect();
    let grad = |k: usize, occ: &[f32], cost: &[f32]| {
        let t = noise(occ.len(), 400 + k as u64);
        (mse(occ, &t).1, mse(cost, &t).1)
    };
    let mut sequential = Trainer::new(&c, train_config(1e-2, accumulate)).unwrap();
    for (k, input) in inputs.iter().enumerate() {
        let (occ, cost) = sequential.forward(input, H, W).unwrap();
        let (g1, g2) = grad(k, &occ, &cost);
        sequential.backward(&g1, &g2).unwrap();
    }

    let mut worker = Trainer::new(&c, train_config(1e-2, accumulate)).unwrap();
    assert!(matches!(
        worker.spawn_backward_worker(0),
        Err(ModelError::BackwardWorker(_))
    ));
    worker.spawn_backward_worker(1).unwrap();
    assert!(worker.has_backward_worker());
    assert!(matches!(
        worker.spawn_backward_worker(1),
        Err(ModelError::BackwardWorker(_))
    ));
    let wait = std::time::Duration::from_secs(60);
    assert!(
        worker.collect_backward(wait).unwrap().is_none(),
        "none submitted"
    );
    let mut stepped = 0;
    let mut collect = |t: &mut Trainer| {
        let (backward, seconds) = t.collect_backward(wait).unwrap().unwrap();
        assert!(seconds > 0.0);
        stepped += usize::from(backward == Backward::Stepped);
    };
    let mut queue = std::collections::VecDeque::<(usize, Outputs)>::new();
    let mut beside = 0;
    for (k, input) in inputs.iter().enumerate() {
        // a step is due before this forward: the backwards before it first
        if !worker.can_forward_ahead() {
            while let Some((j, (occ, cost))) = queue.pop_front() {
                let (g1, g2) = grad(j, &occ, &cost);
                worker.submit_backward(&g1, &g2).unwrap();
            }
            while worker.backwards_running() > 0 {
                collect(&mut worker);
            }
        }
        beside += usize::from(worker.backwards_running() > 0);
        queue.push_back((k, worker.forward(input, H, W).unwrap()));
        // the oldest forward's gradients go to the worker; the next forward runs beside it
        if queue.len() == 2 {
            let (j, (occ, cost)) = queue.pop_front().unwrap();
            let (g1, g2) = grad(j, &occ, &cost);
            worker.submit_backward(&g1, &g2).unwrap();
        }
    }
    let (j, (occ, cost)) = queue.pop_front().unwrap();
    let (g1, g2) = grad(j, &occ, &cost);
    if worker.backwards_running() > 0 {
        // a backward on the calling thread would add to the batch out of order
        assert!(matches!(
            worker.backward(&g1, &g2),
            Err(ModelError::BackwardWorker(_))
        ));
    }
    worker.submit_backward(&g1, &g2).unwrap();
    while worker.backwards_running() > 0 {
        collect(&mut worker);
    }
    assert!(worker.collect_backward(wait).unwrap().is_none());
    assert!(beside >= 3, "only {beside} forwards ran beside a backward");
    assert_eq!(stepped as u64, worker.steps());
    assert_eq!(worker.steps(), sequential.steps());
    assert_eq!(worker.pending(), sequential.pending());
    let (a, b) = (params(worker.net()), params(sequential.net()));
    assert_eq!(a.len(), b.len());
    for (k, (a, b)) in a.iter().zip(&b).enumerate() {
        assert_eq!(a.2, b.2, "parameter {k}");
    }
    assert_eq!(
        worker.eval_net().infer(&inputs[0], H, W).unwrap(),
        sequential.eval_net().infer(&inputs[0], H, W).unwrap()
    );
}

/// Two Adam steps on a fixed sample: non-trivial weights, BN statistics and Adam moments.
fn trained(c: &ModelConfig) -> Trainer {
    let mut trainer = Trainer::new(c, train_config(1e-2, 1)).unwrap();
    let input = sample(c);
    let t = noise(2 * H * W, 41);
    for _ in 0..2 {
        let (occ, cost) = trainer.forward(&input, H, W).unwrap();
        trainer
            .backward(&mse(&occ, &t).1, &mse(&cost, &t).1)
            .unwrap();
    }
    trainer.set_epoch(3);
    trainer
}

fn step_once(trainer: &mut Trainer, c: &ModelConfig) {
    let (occ, cost) = trainer.forward(&sample(c), H, W).unwrap();
    let t = noise(2 * H * W, 51);
    trainer
        .backward(&mse(&occ, &t).1, &mse(&cost, &t).1)
        .unwrap();
}

#[test]
fn checkpoint_round_trip_resumes() {
    let c = tiny();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("net.safetensors");
    let mut trainer = trained(&c);
    trainer.save(&path).unwrap();
    assert!(dir.path().join("net.safetensors.adam").exists());

    let mut resumed = Trainer::load(&path, &c, train_config(1e-2, 1)).unwrap();
    assert_eq!((resumed.epoch(), resumed.steps()), (3, 2));
    let input = sample(&c);
    let before = trainer.eval_net().infer(&input, H, W).unwrap();
    assert_eq!(resumed.eval_net().infer(&input, H, W).unwrap(), before);
    let inference = ForecastNet::load(&path, &c, &cpu_device()).unwrap();
    assert_eq!(inference.infer(&input, H, W).unwrap(), before);

    // Adam's moments resumed: one more step gives the same weights.
    step_once(&mut trainer, &c);
    step_once(&mut resumed, &c);
    for (a, b) in params(trainer.net())
        .iter()
        .zip(params(resumed.net()).iter())
    {
        // Running statistics have burn's random ids; parameters have fixed ones.
        assert!(!a.1 || a.0 == b.0);
        assert!(max_abs_diff(&a.2, &b.2) < 1e-6, "param {:x}", a.0);
    }

    // A weights-only checkpoint starts Adam afresh.
    let weights = dir.path().join("weights.safetensors");
    trainer.eval_net().save(&weights).unwrap();
    let fresh = Trainer::load(&weights, &c, train_config(1e-2, 1)).unwrap();
    assert_eq!((fresh.epoch(), fresh.steps()), (0, 0));
}

#[test]
fn bad_checkpoints_are_refused() {
    let c = tiny();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("net.safetensors");
    trained(&c).save(&path).unwrap();
    let bytes = std::fs::read(&path).unwrap();

    let check = |p: &std::path::Path, config: &ModelConfig, needle: &str| {
        let err = Trainer::load(p, config, train_config(1e-2, 1)).unwrap_err();
        let msg = err.to_string();
        assert!(matches!(err, ModelError::Checkpoint { .. }), "{msg}");
        assert!(
            msg.contains(&p.display().to_string()) || msg.contains("net.safetensors"),
            "{msg}"
        );
        assert!(msg.contains(needle), "{msg}");
    };

    let truncated = dir.path().join("truncated.safetensors");
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    check(&truncated, &c, "truncated");
    std::fs::write(&truncated, &bytes[..4]).unwrap();
    check(&truncated, &c, "truncated");

    check(&dir.path().join("missing.safetensors"), &c, "cannot read");

    let mut other = c.clone();
    other.block_channels[4] = 16;
    check(&path, &other, "config mismatch");

    // A stale optimizer file.
    let adam = dir.path().join("net.safetensors.adam");
    let mut stale = std::fs::read(&adam).unwrap();
    let last = stale.len() - 1;
    stale[last] ^= 0xff;
    std::fs::write(&adam, &stale).unwrap();
    check(&path, &c, "does not belong");
    std::fs::remove_file(&adam).unwrap();
    check(&path, &c, "optimizer state");
}

// ---- the export IR, run by a naive interpreter ----

#[derive(Clone)]
struct Map {
    c: usize,
    h: usize,
    w: usize,
    v: Vec<f32>,
}

impl Map {
    fn at(&self, c: usize, y: usize, x: usize) -> f32 {
        self.v[(c * self.h + y) * self.w + x]
    }
}

fn bn_relu(mut m: Map, bn: &Option<occ_onnx::BatchNorm>, relu: bool) -> Map {
    let hw = m.h * m.w;
    for c in 0..m.c {
        for v in &mut m.v[c * hw..(c + 1) * hw] {
            if let Some(b) = bn {
                *v = (*v - b.mean[c]) / (b.var[c] + b.eps).sqrt() * b.gamma[c] + b.beta[c];
            }
            if relu {
                *v = v.max(0.0);
            }
        }
    }
    m
}

fn naive(spec: &NetSpec, input: Map) -> HashMap<String, Map> {
    let mut env: HashMap<String, Map> = HashMap::new();
    env.insert(spec.input.clone(), input);
    for node in &spec.nodes {
        let x = &env[&node.inputs[0]];
        let out = match &node.op {
            Op::Conv { conv, bn, relu } => {
                assert_eq!(conv.in_channels, x.c);
                let [kh, kw] = conv.kernel;
                let [ph, pw] = conv.padding;
                assert_eq!(conv.stride, [1, 1]);
                let (h, w) = (x.h + 2 * ph + 1 - kh, x.w + 2 * pw + 1 - kw);
                let mut v = vec![0.0; conv.out_channels * h * w];
                for o in 0..conv.out_channels {
                    for y in 0..h {
                        for xx in 0..w {
                            let mut acc = conv.bias.as_ref().map_or(0.0, |b| b[o]);
                            for i in 0..x.c {
                                for ky in 0..kh {
                                    for kx in 0..kw {
                                        let (sy, sx) = (
                                            (y + ky) as isize - ph as isize,
                                            (xx + kx) as isize - pw as isize,
                                        );
                                        if sy < 0
                                            || sx < 0
                                            || sy >= x.h as isize
                                            || sx >= x.w as isize
                                        {
                                            continue;
                                        }
                                        let wt = conv.weight[((o * x.c + i) * kh + ky) * kw + kx];
                                        acc += wt * x.at(i, sy as usize, sx as usize);
                                    }
                                }
                            }
                            v[(o * h + y) * w + xx] = acc;
                        }
                    }
                }
                bn_relu(
                    Map {
                        c: conv.out_channels,
                        h,
                        w,
                        v,
                    },
                    bn,
                    *relu,
                )
            }
            Op::ConvTranspose { conv, bn, relu } => {
                assert_eq!(conv.in_channels, x.c);
                assert_eq!(
                    (conv.kernel, conv.stride, conv.padding),
                    ([2, 2], [2, 2], [0, 0])
                );
                let (h, w) = (2 * x.h, 2 * x.w);
                let oc = conv.out_channels;
                let mut v = vec![0.0; oc * h * w];
                // out[o, 2y+ky, 2x+kx] += in[i, y, x] * weight[i, o, ky, kx]
                for i in 0..x.c {
                    for y in 0..x.h {
                        for xx in 0..x.w {
                            for o in 0..oc {
                                for ky in 0..2 {
                                    for kx in 0..2 {
                                        let wt = conv.weight[((i * oc + o) * 2 + ky) * 2 + kx];
                                        v[(o * h + 2 * y + ky) * w + 2 * xx + kx] +=
                                            wt * x.at(i, y, xx);
                                    }
                                }
                            }
                        }
                    }
                }
                if let Some(b) = &conv.bias {
                    for o in 0..oc {
                        for e in &mut v[o * h * w..(o + 1) * h * w] {
                            *e += b[o];
                        }
                    }
                }
                bn_relu(Map { c: oc, h, w, v }, bn, *relu)
            }
            Op::MaxPool { size } => {
                let (h, w) = (x.h / size, x.w / size);
                let mut v = Vec::with_capacity(x.c * h * w);
                for c in 0..x.c {
                    for y in 0..h {
                        for xx in 0..w {
                            let mut m = f32::NEG_INFINITY;
                            for dy in 0..*size {
                                for dx in 0..*size {
                                    m = m.max(x.at(c, y * size + dy, xx * size + dx));
                                }
                            }
                            v.push(m);
                        }
                    }
                }
                Map { c: x.c, h, w, v }
            }
            Op::UpsampleNearest { factor } => {
                let (h, w) = (x.h * factor, x.w * factor);
                let mut v = Vec::with_capacity(x.c * h * w);
                for c in 0..x.c {
                    for y in 0..h {
                        for xx in 0..w {
                            v.push(x.at(c, y / factor, xx / factor));
                        }
                    }
                }
                Map { c: x.c, h, w, v }
            }
            Op::Concat => {
                let parts: Vec<&Map> = node.inputs.iter().map(|n| &env[n]).collect();
                let (h, w) = (parts[0].h, parts[0].w);
                assert!(parts.iter().all(|p| p.h == h && p.w == w));
                Map {
                    c: parts.iter().map(|p| p.c).sum(),
                    h,
                    w,
                    v: parts.iter().flat_map(|p| p.v.iter().copied()).collect(),
                }
            }
            Op::CastF32 => x.clone(),
        };
        env.insert(node.name.clone(), out);
    }
    env
}

#[test]
fn to_spec_matches_burn_forward() {
    let c = tiny();
    let net = trained(&c).eval_net();
    let spec = net.to_spec([1, 3, H, W]).unwrap();
    assert_eq!(spec.input, "bev_input");
    assert!(!spec.input_u8);
    assert_eq!(spec.outputs, vec!["occupancy_logits", "residual_cost"]);
    let names: std::collections::HashSet<_> = spec.nodes.iter().map(|n| n.name.as_str()).collect();
    assert_eq!(names.len(), spec.nodes.len(), "node names are unique");
    // conv layers + 3 pools + 3 resizes + concat.
    let layers = c.block_layers.iter().sum::<usize>() + 2 * 5;
    assert_eq!(spec.nodes.len(), layers + 3 + 3 + 1);

    // BN running statistics are non-trivial after training, so their order is tested.
    let Op::Conv { bn: Some(bn), .. } = &spec.nodes[0].op else {
        panic!("first node")
    };
    assert!(
        bn.mean.iter().any(|m| m.abs() > 1e-4) && bn.var.iter().any(|v| (v - 1.0).abs() > 1e-4)
    );

    let input = sample(&c);
    let env = naive(
        &spec,
        Map {
            c: 3,
            h: H,
            w: W,
            v: input.clone(),
        },
    );

    // The first conv + BN + ReLU layer alone.
    let x = Tensor::<4>::from_data(TensorData::new(input.clone(), [1, 3, H, W]), &cpu_device());
    let first = net.blocks[0].layers[0]
        .bn
        .forward(net.blocks[0].layers[0].conv.forward(x));
    let first = occ_model::burn::tensor::activation::relu(first)
        .into_data()
        .try_into_vec::<f32>()
        .unwrap();
    assert!(
        max_abs_diff(&first, &env["enc1_0"].v) < 1e-5,
        "{}",
        max_abs_diff(&first, &env["enc1_0"].v)
    );

    // The whole network.
    let (occ, cost) = net.infer(&input, H, W).unwrap();
    let d_occ = max_abs_diff(&occ, &env["occupancy_logits"].v);
    let d_cost = max_abs_diff(&cost, &env["residual_cost"].v);
    assert!(d_occ < 1e-4 && d_cost < 1e-4, "{d_occ} {d_cost}");

    assert!(net.to_spec([2, 3, H, W]).is_err());
    assert!(net.to_spec([1, 4, H, W]).is_err());
}

/// tract's output on the exported file against burn's forward, for a profile's network:
/// one Adam step first, so the folded batch norms carry non-trivial running statistics.
/// The spatial size is reduced (the network is fully convolutional); the channels, widths
/// and depths are the profile's.
fn assert_tract_parity(c: &ModelConfig, h: usize, w: usize) {
    let mut trainer = Trainer::new(c, train_config(1e-3, 1)).unwrap();
    let input: Vec<f32> = noise(c.in_channels * h * w, 3)
        .into_iter()
        .map(|v| if v > 0.6 { 1.0 } else { 0.0 })
        .collect();
    let (occ, cost) = trainer.forward(&input, h, w).unwrap();
    let t = noise(occ.len(), 5);
    trainer
        .backward(&mse(&occ, &t).1, &mse(&cost, &t).1)
        .unwrap();
    let net = trainer.eval_net();
    let (want_occ, want_cost) = net.infer(&input, h, w).unwrap();

    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("net.onnx");
    let spec = net.to_spec([1, c.in_channels, h, w]).unwrap();
    occ_onnx::write_onnx(&spec, &path).unwrap();
    let meta = occ_onnx::read_metadata(&path).unwrap();
    assert!(meta.contains(&(occ_model::METADATA_VARIANT.to_string(), "ours".to_string())));
    let config = meta
        .iter()
        .find(|(k, _)| k == occ_model::METADATA_CONFIG)
        .map(|(_, v)| ModelConfig::from_json(v).unwrap());
    assert_eq!(config.as_ref(), Some(c));
    use tract_onnx::prelude::*;
    let plan = tract_onnx::onnx()
        .model_for_path(&path)
        .unwrap()
        .into_optimized()
        .unwrap()
        .into_runnable()
        .unwrap();
    let x = tract_onnx::prelude::Tensor::from_shape(&[1, c.in_channels, h, w], &input).unwrap();
    let outs = plan.run(tvec!(x.into())).unwrap();
    assert_eq!(outs.len(), 2);
    for (name, got, want) in [
        ("occupancy_logits", &outs[0], &want_occ),
        ("residual_cost", &outs[1], &want_cost),
    ] {
        assert_eq!(got.shape(), &[1, c.horizons, h, w], "{name} shape");
        let got = got.try_as_plain_ram().unwrap();
        let got = got.as_slice::<f32>().unwrap();
        let err = occ_onnx::reference::max_relative_error(got, want);
        assert!(
            err <= 1e-4,
            "{name}: tract vs burn relative error {err:e} > 1e-4"
        );
        assert!(
            want.iter().any(|v| v.abs() > 1e-3),
            "{name}: burn's output is all zero; the comparison would prove nothing"
        );
    }
}

#[test]
fn tract_matches_burn_on_the_cpu_profile_network() {
    assert_tract_parity(&ModelConfig::cpu(45, 7), 64, 40);
}

#[test]
fn tract_matches_burn_on_the_reference_profile_network() {
    assert_tract_parity(&ModelConfig::reference(540, 7), 32, 24);
}

#[test]
fn tract_matches_burn_with_the_present_prior() {
    let c = ModelConfig::cpu(45, 7).with_present_prior((39..45).collect());
    assert_eq!(
        c.param_count(),
        ModelConfig::cpu(45, 7).param_count() + 2 * 7 * 45,
        "two read-outs see the 45 input channels"
    );
    assert_tract_parity(&c, 64, 40);
}

/// With the present-occupancy prior the untrained network is persistence: cells whose
/// present bins above the ground hold a point start near `bias + PRESENT_PRIOR_LOGIT`,
/// the others near the bias; the cost head does not see the prior.
#[test]
fn the_present_prior_starts_as_persistence() {
    let (h, w) = (64, 40);
    let prior: Vec<usize> = (39..45).collect();
    let c = ModelConfig::cpu(45, 7).with_present_prior(prior.clone());
    let net = ForecastNet::new_seeded(&c, &cpu_device(), 3).unwrap();
    let mut input = vec![0.0f32; 45 * h * w];
    // a wall in one present bin, and points of older sweeps and low bins elsewhere
    for row in 0..h {
        input[41 * h * w + row * w + 20] = 1.0;
        input[5 * h * w + row * w + 10] = 1.0;
        input[36 * h * w + row * w + 30] = 1.0;
    }
    let (occ, cost) = net.infer(&input, h, w).unwrap();
    let bias = occ_model::occupancy_head_bias(occ_model::Variant::Ours);
    for t in 0..7 {
        for row in 2..h - 2 {
            let at = |col: usize| occ[t * h * w + row * w + col];
            let wall = at(20);
            assert!(
                (wall - (bias + occ_model::config::PRESENT_PRIOR_LOGIT)).abs() < 1.0,
                "wall {wall}"
            );
            for col in [10, 30] {
                assert!((at(col) - bias).abs() < 1.0, "col {col}: {}", at(col));
            }
        }
    }
    assert!(cost.iter().all(|v| v.abs() < 1.0));
}

// Data-parallel training's arithmetic: N trainers with batch B, their batches summed by an
// all-reduce before each step, end with the weights of one trainer with batch N x B fed
// the same samples, and the ranks agree to the bit. The all-reduce here is an in-process
// one (the sum in rank order, as occ-collective's); the processes and the engine are
// tested by `tests/tests/learn_cli.rs` (`two_local_workers_end_with_the_model_of_one`).

/// Sample `k`: an input and the targets its loss pulls the two outputs to.
struct Sample {
    input: Vec<f32>,
    target: Vec<f32>,
}

fn sample_k(c: &ModelConfig, k: u64) -> Sample {
    Sample {
        input: noise(c.in_channels * H * W, 100 + k)
            .into_iter()
            .map(|v| if v > 0.1 { 1.0 } else { 0.0 })
            .collect(),
        target: noise(c.horizons * H * W, 500 + k),
    }
}

/// Forward, the gradients of a squared error, and the backward (which steps when full).
fn train_on_sample(trainer: &mut Trainer, s: &Sample) {
    let (occ, cost) = trainer.forward(&s.input, H, W).unwrap();
    let n = occ.len() as f32;
    let g_occ: Vec<f32> = occ
        .iter()
        .zip(&s.target)
        .map(|(o, t)| 2.0 * (o - t) / n)
        .collect();
    let g_cost: Vec<f32> = cost
        .iter()
        .zip(&s.target)
        .map(|(o, t)| 2.0 * (o - t) / n)
        .collect();
    trainer.backward(&g_occ, &g_cost).unwrap();
}

/// An in-process all-reduce: every rank leaves its buffer, and each takes the sum in rank
/// order once all have.
struct InProcess {
    rank: usize,
    slots: Arc<Mutex<Vec<Option<Vec<f32>>>>>,
    barrier: Arc<Barrier>,
    calls: Arc<Mutex<usize>>,
}

impl GradReduce for InProcess {
    fn all_reduce_sum(&mut self, buf: Vec<f32>) -> Result<Vec<f32>, String> {
        self.slots.lock().unwrap()[self.rank] = Some(buf);
        self.barrier.wait();
        let sum = {
            let slots = self.slots.lock().unwrap();
            let mut parts = slots.iter().map(|s| s.as_ref().unwrap());
            let mut sum = parts.next().unwrap().clone();
            for p in parts {
                for (s, v) in sum.iter_mut().zip(p) {
                    *s += v;
                }
            }
            sum
        };
        self.barrier.wait();
        if self.rank == 0 {
            *self.calls.lock().unwrap() += 1;
        }
        Ok(sum)
    }

    fn world(&self) -> usize {
        self.slots.lock().unwrap().len()
    }
}

/// The trainable parameters' values, concatenated in the network's order.
fn weights(trainer: &Trainer) -> Vec<f32> {
    params(trainer.net())
        .into_iter()
        .filter(|p| p.1)
        .flat_map(|p| p.2)
        .collect()
}

fn config(accumulate: usize) -> TrainConfig {
    train_config(1e-2, accumulate)
}

const DP_BATCH: usize = 3;

/// Rank `rank`'s shard: rank 0 has 7 samples, rank 1 has 5. The ranks' last batches are
/// partial and of different sizes, so the step after rank 1 is done mixes a full and a
/// partial batch.
fn shard(c: &ModelConfig, rank: usize) -> Vec<Sample> {
    if rank == 0 {
        (0..7).map(|k| sample_k(c, k)).collect()
    } else {
        (100..105).map(|k| sample_k(c, k)).collect()
    }
}

/// One rank of the job: its shard with batch B through `reduce`; the trainer and the steps
/// `finish_batch` took.
fn train_rank(c: &ModelConfig, rank: usize, reduce: Box<dyn GradReduce>) -> (Trainer, u64) {
    let mut trainer = Trainer::new(c, config(DP_BATCH)).unwrap();
    trainer.set_reduce(reduce);
    for s in &shard(c, rank) {
        train_on_sample(&mut trainer, s);
    }
    let steps_at_finish = trainer.finish_batch().unwrap();
    (trainer, steps_at_finish)
}

/// The same batches through one trainer with batch 2B: [x0..x2 y0..y2], [x3..x5 y3 y4]
/// (rank 1's partial batch, sent as it finished), then [x6] (rank 0's last).
fn one_trainer_with_batch_2b(c: &ModelConfig) -> Trainer {
    let (shard0, shard1) = (shard(c, 0), shard(c, 1));
    let mut one = Trainer::new(c, config(2 * DP_BATCH)).unwrap();
    for s in shard0[0..3].iter().chain(&shard1[0..3]) {
        train_on_sample(&mut one, s);
    }
    assert_eq!(one.steps(), 1);
    for s in shard0[3..6].iter().chain(&shard1[3..5]) {
        train_on_sample(&mut one, s);
    }
    assert!(one.step());
    train_on_sample(&mut one, &shard0[6]);
    assert!(one.step());
    one
}

/// `|a - b| / |b|`, after checking that training moved `b` from the initial weights.
fn relative_difference(c: &ModelConfig, a: &[f32], b: &[f32]) -> f64 {
    let dist = |x: &[f32], y: &[f32]| {
        x.iter()
            .zip(y)
            .map(|(p, q)| f64::from(p - q).powi(2))
            .sum::<f64>()
            .sqrt()
    };
    let norm = b.iter().map(|v| f64::from(*v).powi(2)).sum::<f64>().sqrt();
    let start = weights(&Trainer::new(c, config(DP_BATCH)).unwrap());
    let moved = dist(&start, b);
    assert!(moved > 1e-3 * norm, "training moved the weights by {moved}");
    dist(a, b) / norm
}

#[test]
fn two_ranks_with_batch_b_train_as_one_trainer_with_batch_2b() {
    let c = tiny();
    let slots = Arc::new(Mutex::new(vec![None, None]));
    let barrier = Arc::new(Barrier::new(2));
    let calls = Arc::new(Mutex::new(0));
    let run_rank = |rank: usize| {
        let reduce = InProcess {
            rank,
            slots: Arc::clone(&slots),
            barrier: Arc::clone(&barrier),
            calls: Arc::clone(&calls),
        };
        let c = c.clone();
        std::thread::spawn(move || train_rank(&c, rank, Box::new(reduce)))
    };
    let h0 = run_rank(0);
    let h1 = run_rank(1);
    let (r0, finish0) = h0.join().unwrap();
    let (r1, finish1) = h1.join().unwrap();
    let one = one_trainer_with_batch_2b(&c);

    assert_eq!((r0.steps(), r1.steps(), one.steps()), (3, 3, 3));
    assert_eq!(*calls.lock().unwrap(), 3, "one all-reduce per step");
    // at its end rank 0 had its last sample left: one step; rank 1 ended first and took
    // part in two steps (its partial batch with rank 0's third batch, then rank 0's last)
    assert_eq!((finish0, finish1), (1, 2));
    let (w0, w1) = (weights(&r0), weights(&r1));
    assert!(
        w0.iter().zip(&w1).all(|(a, b)| a.to_bits() == b.to_bits()),
        "the ranks' weights differ"
    );
    let rel = relative_difference(&c, &w0, &weights(&one));
    eprintln!("relative difference to one trainer: {rel:.3e}");
    assert!(rel <= 1e-5, "relative difference {rel}");
}

/// occ-collective's engine as the trainer's all-reduce.
struct Engine(occ_collective::Collective);

impl GradReduce for Engine {
    fn all_reduce_sum(&mut self, buf: Vec<f32>) -> Result<Vec<f32>, String> {
        self.0.all_reduce_sum(buf).map_err(|e| e.to_string())
    }
    fn world(&self) -> usize {
        self.0.world() as usize
    }
}

const LOOPBACK_CHILD: &str = "OCC_MODEL_TEST_LOOPBACK_RANK1";

/// Rank 1 of the loopback test (run by it as a child process): its shard through the real
/// engine, its weights written where the parent reads them.
#[test]
#[ignore = "rank 1 of two_workers_on_loopback_train_as_one_trainer_with_batch_2b"]
fn loopback_rank_one() {
    let value = std::env::var(LOOPBACK_CHILD).unwrap();
    let (port, out) = value.split_once(':').unwrap();
    let spec = occ_collective::JoinSpec::local(1, 2, port.parse().unwrap());
    let collective = occ_collective::Collective::join(&spec).unwrap();
    let (trainer, _) = train_rank(&tiny(), 1, Box::new(Engine(collective)));
    let bytes: Vec<u8> = weights(&trainer)
        .iter()
        .flat_map(|w| w.to_le_bytes())
        .collect();
    std::fs::write(out, bytes).unwrap();
}

/// Two worker processes on loopback, each with batch B, their gradients summed by
/// occ-collective's engine: the weights of one trainer with batch 2B on the same samples.
#[test]
fn two_workers_on_loopback_train_as_one_trainer_with_batch_2b() {
    let c = tiny();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("rank1.f32");
    let port = {
        let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        l.local_addr().unwrap().port()
    };
    let mut child = std::process::Command::new(std::env::current_exe().unwrap())
        .args(["--ignored", "--exact", "loopback_rank_one", "--nocapture"])
        .env(LOOPBACK_CHILD, format!("{port}:{}", out.display()))
        .stdout(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let collective = occ_collective::Collective::join(&occ_collective::JoinSpec::local(0, 2, port));
    let collective = match collective {
        Ok(c) => c,
        Err(e) => {
            let _ = child.kill();
            panic!("{e}");
        }
    };
    let (r0, _) = train_rank(&c, 0, Box::new(Engine(collective)));
    let (w0, steps) = (weights(&r0), r0.steps());
    // the collective goes with the trainer: both ranks close their connections
    drop(r0);
    assert!(child.wait().unwrap().success(), "rank 1 failed");
    let w1: Vec<f32> = std::fs::read(&out)
        .unwrap()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    assert_eq!(steps, 3);
    assert!(
        w0.len() == w1.len() && w0.iter().zip(&w1).all(|(a, b)| a.to_bits() == b.to_bits()),
        "the two processes' weights differ"
    );
    let rel = relative_difference(&c, &w0, &weights(&one_trainer_with_batch_2b(&c)));
    eprintln!("two processes against one trainer: relative difference {rel:.3e}");
    assert!(rel <= 1e-5, "relative difference {rel}");
}

#[test]
fn a_failed_all_reduce_is_an_error_not_a_step() {
    struct Broken;
    impl GradReduce for Broken {
        fn all_reduce_sum(&mut self, _: Vec<f32>) -> Result<Vec<f32>, String> {
            Err("rank 1 died".into())
        }
        fn world(&self) -> usize {
            2
        }
    }
    let c = tiny();
    let mut trainer = Trainer::new(&c, config(2)).unwrap();
    trainer.set_reduce(Box::new(Broken));
    let s = sample_k(&c, 1);
    let (occ, cost) = trainer.forward(&s.input, H, W).unwrap();
    let g = vec![0.01; occ.len()];
    let _ = cost;
    trainer.backward(&g, &g).unwrap();
    let (occ, _) = trainer.forward(&s.input, H, W).unwrap();
    let err = trainer.backward(&vec![0.01; occ.len()], &g).unwrap_err();
    assert!(err.to_string().contains("rank 1 died"), "{err}");
    assert_eq!(trainer.steps(), 0);
    assert!(
        trainer
            .finish_batch()
            .unwrap_err()
            .to_string()
            .contains("rank 1 died")
    );
}
