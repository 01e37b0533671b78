//! Instants as distinct types: the monotonic clock of every deadline and the wall clock of the
//! protocol's send stamps are both nanoseconds, and passed side by side they could be swapped
//! unnoticed.

/// An instant on the monotonic clock, ns (origin arbitrary: compare, don't display).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct MonoNs(pub u64);

/// An instant on the wall clock, ns since the Unix epoch (it can jump: stamps only).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct UnixNs(pub u64);
