//! Several odgpu processes as one job: which one this process is (its rank among `size`, and
//! among the ranks on its own machine), and the few collective operations data-parallel training
//! and the sharded folder commands need. With the `mpi` feature the job is an MPI one (started by
//! `mpirun` or `srun`; Open MPI, MPICH); without the feature, or without a launcher, the process is
//! rank 0 of 1 and every collective is the identity.
//!
//! Every collective must be called by every rank, in the same order: the callers keep their
//! control flow identical on all ranks (decisions are broadcast from rank 0 or reduced), and an
//! error on any rank ends the whole job (`abort`) rather than leaving the others waiting.

#[cfg(feature = "mpi")]
mod mpi_world;

/// This process's place in the job and the channel to the other ranks.
pub struct Comm {
    rank: usize,
    size: usize,
    local_rank: usize,
    local_size: usize,
    #[cfg(feature = "mpi")]
    mpi: Option<mpi_world::MpiWorld>,
}

impl Comm {
    /// One process alone: rank 0 of 1.
    pub fn solo() -> Comm {
        Comm {
            rank: 0,
            size: 1,
            local_rank: 0,
            local_size: 1,
            #[cfg(feature = "mpi")]
            mpi: None,
        }
    }

    /// The job this process belongs to: with the `mpi` feature, MPI's world (rank 0 of 1 when not
    /// started by a launcher); without it, `solo`. Call once, before any other thread starts; the
    /// job ends (MPI_Finalize) when the returned value is dropped.
    pub fn init() -> Comm {
        #[cfg(feature = "mpi")]
        if let Some(w) = mpi_world::MpiWorld::init() {
            let (rank, size, local_rank, local_size) = w.place();
            return Comm { rank, size, local_rank, local_size, mpi: Some(w) };
        }
        Comm::solo()
    }

    pub fn rank(&self) -> usize {
        self.rank
    }
    pub fn size(&self) -> usize {
        self.size
    }
    /// The rank among the processes on this machine (which picks the adapter).
    pub fn local_rank(&self) -> usize {
        self.local_rank
    }
    pub fn local_size(&self) -> usize {
        self.local_size
    }
    /// Rank 0: the one that writes the run's files and prints the totals.
    pub fn is_root(&self) -> bool {
        self.rank == 0
    }
    /// More than one process.
    pub fn is_distributed(&self) -> bool {
        self.size > 1
    }

    /// Whether item `i` of a list every rank holds in the same order is this rank's: items are
    /// dealt round-robin, so every rank's share differs by at most one.
    pub fn owns(&self, i: usize) -> bool {
        i % self.size == self.rank
    }

    /// This rank's items of `items` (see `owns`).
    pub fn shard<T>(&self, items: Vec<T>) -> Vec<T> {
        items.into_iter().enumerate().filter(|(i, _)| self.owns(*i)).map(|(_, x)| x).collect()
    }

    /// Every rank's `data` summed element-wise, in place on every rank.
    pub fn sum_f32(&self, data: &mut [f32]) {
        #[cfg(feature = "mpi")]
        if let Some(w) = &self.mpi {
            w.sum_f32(data);
        }
        let _ = data;
    }

    /// As `sum_f32`, in double precision.
    pub fn sum_f64(&self, data: &mut [f64]) {
        #[cfg(feature = "mpi")]
        if let Some(w) = &self.mpi {
            w.sum_f64(data);
        }
        let _ = data;
    }

    /// The element-wise maximum over the ranks, in place on every rank.
    pub fn max_f64(&self, data: &mut [f64]) {
        #[cfg(feature = "mpi")]
        if let Some(w) = &self.mpi {
            w.max_f64(data);
        }
        let _ = data;
    }

    /// Rank 0's `data` on every rank.
    pub fn broadcast_u64(&self, data: &mut [u64]) {
        #[cfg(feature = "mpi")]
        if let Some(w) = &self.mpi {
            w.broadcast_u64(data);
        }
        let _ = data;
    }

    /// Rank 0's value of a flag, on every rank.
    pub fn broadcast_bool(&self, value: bool) -> bool {
        let mut v = [value as u64];
        self.broadcast_u64(&mut v);
        v[0] != 0
    }

    /// Waits until every rank has come here.
    pub fn barrier(&self) {
        #[cfg(feature = "mpi")]
        if let Some(w) = &self.mpi {
            w.barrier();
        }
    }

    /// Whether every rank holds the same `value` (rank 0's is broadcast and each compares).
    pub fn all_equal(&self, value: u64) -> bool {
        if !self.is_distributed() {
            return true;
        }
        let mut root = [value];
        self.broadcast_u64(&mut root);
        let mut differ = [(root[0] != value) as u64 as f64];
        self.sum_f64(&mut differ);
        differ[0] == 0.0
    }

    /// Ends every rank of the job with `code` (MPI_Abort): what a rank that fails does, so the
    /// others do not wait for it forever. A process alone just exits.
    pub fn abort(&self, code: i32) -> ! {
        #[cfg(feature = "mpi")]
        if let Some(w) = &self.mpi {
            w.abort(code);
        }
        std::process::exit(code)
    }

    /// "rank R of N: " where there are several, else nothing: the prefix of a rank's own messages.
    pub fn prefix(&self) -> String {
        if self.is_distributed() {
            format!("rank {} of {}: ", self.rank, self.size)
        } else {
            String::new()
        }
    }
}

/// An error that every rank of a job reaches together, at the same point (a setting that does not
/// split, a stop every rank agreed on): the ranks then exit in order with it, printed once by rank
/// 0, rather than one of them ending the others with MPI_Abort. Any other error on any rank aborts
/// the job.
#[derive(Debug)]
pub struct EveryRank(pub String);

impl std::fmt::Display for EveryRank {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for EveryRank {}

/// `message` as an error every rank of the job reaches together (see [`EveryRank`]).
pub fn every_rank(message: impl Into<String>) -> anyhow::Error {
    EveryRank(message.into()).into()
}

/// A fingerprint of f32 values, their bits in order (FNV-1a): equal on two ranks exactly when
/// they hold the same values.
pub fn fingerprint(values: &[f32]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for v in values {
        h ^= v.to_bits() as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}
