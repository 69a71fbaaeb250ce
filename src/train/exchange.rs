//! Data-parallel training's one exchange per optimiser step: every trainable gradient (the loss
//! weights' included) and the step's tallies (loss, batch count, samples, a stop request) are
//! packed into one flat buffer, summed over the ranks in a single all-reduce, and unpacked, so
//! every rank then clips and steps AdamW on the same gradients and stays bit-for-bit in step.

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
    pub(super) const LEN: usize = 4;
    pub(super) fn pack(&self) -> [f32; StepTally::LEN] {
        [self.loss_sum as f32, self.batches as f32, self.samples as f32, self.stop as f32]
    }
    pub(super) fn unpack(v: &[f32]) -> StepTally {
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
