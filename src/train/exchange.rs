//! Data-parallel training's one exchange per optimiser step: every trainable gradient (the loss
//! weights' included) and the step's tallies (loss, batch count, samples, a stop request) are
//! packed into one flat buffer, summed over the ranks in a single all-reduce, and unpacked, so
//! every rank then clips and steps AdamW on the same gradients and stays bit-for-bit in step.

use std::time::Instant;

use anyhow::Result;

use super::Trainer;
use crate::dist::{fingerprint, Comm};

/// The tallies of one optimiser step that the ranks add up with the gradients.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StepTally {
    /// Sum of the micro-batches' losses (each times the accumulation count).
    pub loss_sum: f64,
    /// Micro-batches that had samples.
    pub batches: usize,
    pub samples: usize,
    /// Ranks asked to stop (Ctrl-C) at this step.
    pub stop: usize,
}

impl StepTally {
    const LEN: usize = 4;
    fn pack(&self) -> [f32; StepTally::LEN] {
        [self.loss_sum as f32, self.batches as f32, self.samples as f32, self.stop as f32]
    }
    fn unpack(v: &[f32]) -> StepTally {
        StepTally { loss_sum: v[0] as f64, batches: v[1] as usize, samples: v[2] as usize, stop: v[3] as usize }
    }
}

/// What the exchanges of a run have cost so far.
#[derive(Clone, Copy, Debug, Default)]
pub struct ExchangeCost {
    pub steps: usize,
    /// Values (f32) per exchange.
    pub values: usize,
    /// Seconds waiting for the slowest rank to finish its share, in the all-reduce itself, and
    /// in all of the exchange (with the copies to and from the device).
    pub wait_seconds: f64,
    pub reduce_seconds: f64,
    pub total_seconds: f64,
}

impl Trainer<'_> {
    /// Values (f32) one exchange sends: every trainable element, a flag per tensor and the
    /// tallies.
    pub fn exchange_values(&self) -> usize {
        self.trainable.iter().map(|p| p.value.numel()).sum::<usize>() + self.trainable.len() + StepTally::LEN
    }

    /// Sums this rank's gradients and `tally` with every other rank's; returns the job's tally.
    /// One process alone returns `tally` and touches nothing.
    pub fn exchange(&self, comm: &Comm, tally: StepTally) -> Result<StepTally> {
        if !comm.is_distributed() {
            return Ok(tally);
        }
        let begin = Instant::now();
        let gpu = self.gpu;
        let n: usize = self.trainable.iter().map(|p| p.value.numel()).sum();
        // Gathered on the device, read back once: a rank with no gradient for a tensor (every
        // sample of its share unreadable) sends zeros for it.
        let flat = gpu.zeros(&[n.max(1)])?;
        let mut at = 0;
        for p in &self.trainable {
            if let Some(g) = p.grad.borrow().as_ref() {
                gpu.copy_elements(g, 0, &flat, at, g.numel())?;
            }
            at += p.value.numel();
        }
        let mut host = gpu.to_vec(&flat)?;
        host.truncate(n);
        // Which tensors have a gradient here: one that no rank has stays without one (AdamW
        // skips it, as one process would), not a zero gradient that weight decay would act on.
        host.extend(self.trainable.iter().map(|p| p.grad.borrow().is_some() as u8 as f32));
        host.extend_from_slice(&tally.pack());
        // The wait for the slowest rank apart from the transfer itself: the first is load
        // imbalance (or a slower device), only the second is what more ranks or a slower network
        // would cost.
        let wait = Instant::now();
        comm.barrier();
        let wait_seconds = wait.elapsed().as_secs_f64();
        let reduce = Instant::now();
        comm.sum_f32(&mut host);
        let reduce_seconds = reduce.elapsed().as_secs_f64();
        let (grads, rest) = host.split_at(n);
        let (present, job) = rest.split_at(self.trainable.len());
        gpu.overwrite(&flat, if n == 0 { &[0.0] } else { grads })?;
        let mut at = 0;
        for (p, &has) in self.trainable.iter().zip(present) {
            let numel = p.value.numel();
            let mut grad = p.grad.borrow_mut();
            if has > 0.0 {
                if grad.is_none() {
                    *grad = Some(gpu.empty(p.value.shape())?);
                }
                gpu.copy_elements(&flat, at, grad.as_ref().unwrap(), 0, numel)?;
            }
            at += numel;
        }
        let job = StepTally::unpack(job);
        let mut cost = self.exchange_cost.get();
        cost.steps += 1;
        cost.values = self.exchange_values();
        cost.wait_seconds += wait_seconds;
        cost.reduce_seconds += reduce_seconds;
        cost.total_seconds += begin.elapsed().as_secs_f64();
        self.exchange_cost.set(cost);
        Ok(job)
    }

    /// What the exchanges have cost so far.
    pub fn exchange_cost(&self) -> ExchangeCost {
        self.exchange_cost.get()
    }

    /// A fingerprint of the trainable weights, the loss weights and the step: the ranks of a job
    /// must start from the same (a resumed run read from a folder every rank sees).
    pub fn fingerprint(&self) -> Result<u64> {
        let mut h = self.step;
        for p in self.trainable.iter().chain(std::iter::once(&self.weights)) {
            h = h.rotate_left(5) ^ fingerprint(&self.gpu.to_vec(&p.value)?);
        }
        Ok(h)
    }
}
