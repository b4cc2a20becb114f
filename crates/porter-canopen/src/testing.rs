//! Fixtures for the in-memory bus tests of porter crates (this crate's, canio's, the simulated
//! robot's): not part of the protocol.

/// A test rig on a simulated clock that advances in fixed steps (a master, devices and an
/// in-memory bus between them).
pub trait Stepped {
    /// The simulated time, ns.
    fn now_ns(&self) -> u64;

    /// One step of the rig's clock (and everything due in it).
    fn step(&mut self);

    /// Steps for `ns`.
    fn run_for(&mut self, ns: u64) {
        let end = self.now_ns() + ns;
        while self.now_ns() < end {
            self.step();
        }
    }

    /// Steps until `cond` holds: the time it first held, or `None` after `max_ns`.
    fn run_until(&mut self, max_ns: u64, mut cond: impl FnMut(&Self) -> bool) -> Option<u64>
    where
        Self: Sized,
    {
        let end = self.now_ns() + max_ns;
        while self.now_ns() < end {
            self.step();
            if cond(self) {
                return Some(self.now_ns());
            }
        }
        None
    }
}
