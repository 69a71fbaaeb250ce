//! The MPI side of `Comm` (the `mpi` feature, through rsmpi): the only file that calls MPI.

use mpi::collective::SystemOperation;
use mpi::topology::{Communicator, SimpleCommunicator};
use mpi::traits::*;

pub(super) struct MpiWorld {
    world: SimpleCommunicator,
    /// The ranks on this machine (MPI_COMM_TYPE_SHARED), for the node-local rank.
    local: SimpleCommunicator,
    /// Finalises MPI when dropped: after the communicators.
    _universe: mpi::environment::Universe,
}

impl MpiWorld {
    /// MPI initialised for one calling thread (only the main thread talks to the other ranks);
    /// None when MPI was already initialised.
    pub(super) fn init() -> Option<MpiWorld> {
        let universe = mpi::initialize()?;
        let world = universe.world();
        let local = world.split_shared(world.rank());
        Some(MpiWorld { world, local, _universe: universe })
    }

    /// (rank, size, local rank, local size).
    pub(super) fn place(&self) -> (usize, usize, usize, usize) {
        (self.world.rank() as usize, self.world.size() as usize, self.local.rank() as usize, self.local.size() as usize)
    }

    pub(super) fn sum_f32(&self, data: &mut [f32]) {
        let send = data.to_vec();
        self.world.all_reduce_into(&send[..], data, SystemOperation::sum());
    }

    pub(super) fn sum_f64(&self, data: &mut [f64]) {
        let send = data.to_vec();
        self.world.all_reduce_into(&send[..], data, SystemOperation::sum());
    }

    pub(super) fn max_f64(&self, data: &mut [f64]) {
        let send = data.to_vec();
        self.world.all_reduce_into(&send[..], data, SystemOperation::max());
    }

    pub(super) fn broadcast_u64(&self, data: &mut [u64]) {
        self.world.process_at_rank(0).broadcast_into(data);
    }

    pub(super) fn barrier(&self) {
        self.world.barrier();
    }

    pub(super) fn abort(&self, code: i32) -> ! {
        self.world.abort(code)
    }
}
