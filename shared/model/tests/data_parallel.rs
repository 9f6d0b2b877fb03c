//! Data-parallel training's arithmetic: N trainers with batch B, their batches summed by an
//! all-reduce before each step, end with the weights of one trainer with batch N x B fed
//! the same samples; and the ranks agree to the bit. The all-reduce here is an in-process
//! one (the sum in rank order, as occ-collective's); the processes and the engine are
//! tested by `tests/tests/train_dp.rs`.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test helpers outside #[test] functions

use std::sync::{Arc, Barrier, Mutex};

use occ_model::burn::module::{Module, ModuleVisitor, Param};
use occ_model::burn::tensor::Tensor;
use occ_model::{GradReduce, ModelConfig, TrainConfig, Trainer};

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

/// Sample `k`: an input and the targets its loss pulls the two outputs to.
struct Sample {
    input: Vec<f32>,
    target: Vec<f32>,
}

fn sample(c: &ModelConfig, k: u64) -> Sample {
    Sample {
        input: noise(c.in_channels * H * W, 100 + k)
            .into_iter()
            .map(|v| if v > 0.1 { 1.0 } else { 0.0 })
            .collect(),
        target: noise(c.horizons * H * W, 500 + k),
    }
}

/// Forward, the gradients of a squared error, and the backward (which steps when full).
fn train_on(trainer: &mut Trainer, s: &Sample) {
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

struct Trainable {
    values: Vec<Vec<f32>>,
}

impl ModuleVisitor for Trainable {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if param.is_require_grad() {
            self.values
                .push(param.val().into_data().try_into_vec::<f32>().unwrap());
        }
    }
}

fn weights(trainer: &Trainer) -> Vec<f32> {
    let mut t = Trainable { values: Vec::new() };
    trainer.net().visit(&mut t);
    t.values.concat()
}

fn config(accumulate: usize) -> TrainConfig {
    TrainConfig {
        lr: 1e-2,
        lr_decay_every_epochs: 5,
        lr_decay: 0.1,
        accumulate,
        seed: 11,
    }
}

#[test]
fn two_ranks_with_batch_b_train_as_one_trainer_with_batch_2b() {
    let c = tiny();
    const B: usize = 3;
    // rank 0 has 7 samples, rank 1 has 5: the ranks' last batches are partial and of
    // different sizes, so the step after rank 1 is done mixes a full and a partial batch
    let shard0: Vec<Sample> = (0..7).map(|k| sample(&c, k)).collect();
    let shard1: Vec<Sample> = (100..105).map(|k| sample(&c, k)).collect();

    let slots = Arc::new(Mutex::new(vec![None, None]));
    let barrier = Arc::new(Barrier::new(2));
    let calls = Arc::new(Mutex::new(0));
    let run_rank = |rank: usize, shard: Vec<Sample>| {
        let reduce = InProcess {
            rank,
            slots: Arc::clone(&slots),
            barrier: Arc::clone(&barrier),
            calls: Arc::clone(&calls),
        };
        let c = c.clone();
        std::thread::spawn(move || {
            let mut trainer = Trainer::new(&c, config(B)).unwrap();
            trainer.set_reduce(Box::new(reduce));
            for s in &shard {
                train_on(&mut trainer, s);
            }
            let steps_at_finish = trainer.finish_batch().unwrap();
            (trainer, steps_at_finish)
        })
    };
    let h0 = run_rank(0, shard0);
    let h1 = run_rank(1, shard1);
    let (r0, finish0) = h0.join().unwrap();
    let (r1, finish1) = h1.join().unwrap();

    // The same batches through one trainer with batch 2B: [x0..x2 y0..y2], [x3..x5 y3 y4]
    // (rank 1's partial batch, sent as it finished), then [x6] (rank 0's last).
    let shard0: Vec<Sample> = (0..7).map(|k| sample(&c, k)).collect();
    let shard1: Vec<Sample> = (100..105).map(|k| sample(&c, k)).collect();
    let mut one = Trainer::new(&c, config(2 * B)).unwrap();
    for s in shard0[0..3].iter().chain(&shard1[0..3]) {
        train_on(&mut one, s);
    }
    assert_eq!(one.steps(), 1);
    for s in shard0[3..6].iter().chain(&shard1[3..5]) {
        train_on(&mut one, s);
    }
    assert!(one.step());
    train_on(&mut one, &shard0[6]);
    assert!(one.step());

    assert_eq!((r0.steps(), r1.steps(), one.steps()), (3, 3, 3));
    assert_eq!(*calls.lock().unwrap(), 3, "one all-reduce per step");
    // at its end rank 0 had its last sample left: one step; rank 1 ended first and took
    // part in two steps (its partial batch with rank 0's third batch, then rank 0's last)
    assert_eq!((finish0, finish1), (1, 2));
    let (w0, w1, w) = (weights(&r0), weights(&r1), weights(&one));
    assert!(
        w0.iter().zip(&w1).all(|(a, b)| a.to_bits() == b.to_bits()),
        "the ranks' weights differ"
    );
    let diff: f64 = w0
        .iter()
        .zip(&w)
        .map(|(a, b)| f64::from(a - b).powi(2))
        .sum::<f64>()
        .sqrt();
    let norm: f64 = w.iter().map(|b| f64::from(*b).powi(2)).sum::<f64>().sqrt();
    let start = weights(&Trainer::new(&c, config(B)).unwrap());
    let moved: f64 = start
        .iter()
        .zip(&w)
        .map(|(a, b)| f64::from(a - b).powi(2))
        .sum::<f64>()
        .sqrt();
    eprintln!("relative difference to one trainer: {:.3e}", diff / norm);
    assert!(moved > 1e-3 * norm, "training moved the weights by {moved}");
    assert!(
        diff <= 1e-5 * norm,
        "relative difference {} (|w| {norm}, moved {moved})",
        diff / norm
    );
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
    let s = sample(&c, 1);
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
