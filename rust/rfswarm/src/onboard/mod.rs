//! The flight-software profile: what one agent runs on board.
//!
//! Everything here allocates only at construction ([`AgentController::new`],
//! [`FixedPhd::new`], [`read_package`]); the per-cycle calls ([`AgentController::control`],
//! [`FixedPhd::step`], [`FixedPhd::extract_into`], [`FixedPhd::evaluate`]) never touch the heap,
//! never panic on any input, and run in time bounded by the capacities fixed at construction.
//! Errors are the allocation-free, `Copy` [`Fault`] codes (the C interface returns them as
//! integers). Works with the crate's `std` feature off (`#![no_std]` + `alloc`).

mod controller;
mod observer;
mod package;

pub(crate) use controller::subtract_block;
pub use controller::{AgentController, agent_controls};
pub use observer::{FixedPhd, ScanReport};
pub use package::{
    AgentPackage, CphdParams, HEADER_LEN, MAGIC, MAX_CAPACITY, MAX_DIM, MAX_SLOTS, MAX_STEPS,
    ObserverParams, PackageError, VERSION, check_package, crc32, read_package, write_package,
};

/// On-board error codes (stable integers for the C interface).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(i32)]
pub enum Fault {
    /// package shorter than its header, a declared size that does not fit, or trailing bytes
    PackageSize = 1,
    /// not an agent package (magic)
    PackageMagic = 2,
    /// unsupported format version
    PackageVersion = 3,
    /// CRC-32 mismatch
    PackageChecksum = 4,
    /// inconsistent contents (index out of range, probability outside [0, 1], not SPD, ...)
    PackageInvalid = 5,
    /// a NaN or infinity in a package, a state or a measurement
    NonFinite = 6,
    /// a buffer of the wrong length
    Shape = 7,
    /// step index beyond the agent's schedule
    StepOutOfRange = 8,
    /// a covariance became numerically indefinite
    NotPositiveDefinite = 9,
    /// the cardinalized observer's distribution lost its mass at or below `max_cardinality`,
    /// or the measurements have zero likelihood under it
    Cardinality = 10,
}

impl Fault {
    /// The integer code.
    pub fn code(self) -> i32 {
        self as i32
    }
}

impl core::fmt::Display for Fault {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        let s = match self {
            Fault::PackageSize => "package: size mismatch",
            Fault::PackageMagic => "package: bad magic (not an rfswarm agent package)",
            Fault::PackageVersion => "package: unsupported version",
            Fault::PackageChecksum => "package: checksum mismatch",
            Fault::PackageInvalid => "package: invalid contents",
            Fault::NonFinite => "NaN or infinity in input",
            Fault::Shape => "buffer of the wrong length",
            Fault::StepOutOfRange => "step beyond the schedule",
            Fault::NotPositiveDefinite => "covariance not positive definite",
            Fault::Cardinality => "cardinality distribution: no mass below max_cardinality",
        };
        f.write_str(s)
    }
}

#[cfg(test)]
mod tests;
