//! The agent package: what the ground computes and one agent flies, in a versioned, checksummed,
//! little-endian binary format (`docs/flight.md` has the byte layout).
//!
//! Reading validates everything before anything is trusted: magic, version, the declared length
//! against the buffer, the CRC-32 (IEEE 802.3, as `zlib.crc32`) over every byte before it, every size
//! against the bytes that remain (no allocation is sized from an unchecked field), every float
//! finite, indices in range, probabilities in [0, 1], covariances symmetric positive (semi)definite.
//! Any failure is a [`Fault`], never a panic.

use alloc::string::ToString;
use alloc::vec::Vec;

use super::Fault;

/// The 8-byte magic at offset 0.
pub const MAGIC: [u8; 8] = *b"RFSWAGNT";
/// The format version written for a cardinalized observer (version 1, the PHD observer's, has no
/// cardinality fields; this reader reads both, and writes version 1 when it can).
pub const VERSION: u16 = 2;
/// Header: magic (8), version (2), reserved (2), total length (4).
pub const HEADER_LEN: usize = 16;
/// Largest sizes accepted (bounds on what flight software will ever be asked to hold).
pub const MAX_SLOTS: usize = 4096;
/// Largest horizon accepted (steps).
pub const MAX_STEPS: usize = 1 << 20;
/// Largest state / measurement dimension accepted.
pub const MAX_DIM: usize = 16;
/// Largest component / measurement capacity accepted.
pub const MAX_CAPACITY: usize = 1 << 16;

/// CRC-32 (IEEE, reflected, polynomial 0xEDB88320), bitwise — no table, no allocation.
pub fn crc32(bytes: &[u8]) -> u32 {
    let mut crc = 0xFFFF_FFFFu32;
    for &b in bytes {
        crc ^= b as u32;
        for _ in 0..8 {
            let mask = (crc & 1).wrapping_neg();
            crc = (crc >> 1) ^ (0xEDB8_8320 & mask);
        }
    }
    !crc
}

/// Observer parameters carried by a package (the GM-PHD model and its reduction settings).
#[derive(Debug, Clone, PartialEq)]
pub struct ObserverParams {
    /// state dimension
    pub dim_x: usize,
    /// measurement dimension
    pub dim_z: usize,
    /// motion matrix (dx×dx)
    pub f: Vec<f64>,
    /// process noise (dx×dx, PSD)
    pub q: Vec<f64>,
    /// measurement matrix (dz×dx)
    pub h: Vec<f64>,
    /// measurement noise (dz×dz, SPD)
    pub r: Vec<f64>,
    /// survival probability
    pub p_survival: f64,
    /// detection probability
    pub p_detection: f64,
    /// constant clutter intensity κ
    pub clutter_intensity: f64,
    /// birth weights
    pub birth_weights: Vec<f64>,
    /// birth means (n_b·dx)
    pub birth_means: Vec<f64>,
    /// birth covariances (n_b·dx²)
    pub birth_covs: Vec<f64>,
    /// prune threshold T
    pub prune_threshold: f64,
    /// merge threshold U
    pub merge_threshold: f64,
    /// J_max
    pub max_components: usize,
    /// measurements per scan the observer is sized for
    pub max_measurements: usize,
    /// χ² gate probability (None: no gating)
    pub gate_probability: Option<f64>,
    /// the cardinalized observer (GM-CPHD; format version 2), None: the PHD
    pub cphd: Option<CphdParams>,
}

/// The cardinalized observer's parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CphdParams {
    /// mean number of clutter points per scan (Poisson)
    pub clutter_rate: f64,
    /// largest number of targets of the cardinality distribution
    pub max_cardinality: usize,
}

/// A parsed, validated agent package.
#[derive(Debug, Clone, PartialEq)]
pub struct AgentPackage {
    /// this agent's slot in the formation
    pub slot: usize,
    /// number of slots of the plan
    pub n_slots: usize,
    /// step length (s)
    pub dt: f64,
    /// per-axis thrust bound (m/s²), if any
    pub u_max: Option<f64>,
    /// in-neighbour slots, ascending, including `slot`
    pub neighbours: Vec<usize>,
    /// gain blocks F_{slot,j} (3×6 row-major) per in-neighbour, in `neighbours` order
    pub gains: Vec<f64>,
    /// the agent's nominal controls ū_k (T·3)
    pub u_nominal: Vec<f64>,
    /// nominal states x̄_{j,k} of the in-neighbours (T·n_in·6)
    pub x_nominal: Vec<f64>,
    /// desired formation positions (T+1 · n_slots · 3)
    pub formation: Vec<f64>,
    /// observer parameters
    pub observer: ObserverParams,
}

impl AgentPackage {
    /// Horizon T (steps).
    pub fn horizon(&self) -> usize {
        self.u_nominal.len() / 3
    }
}

/// Why a package was refused: the [`Fault`] (its code for C callers), the field of the format
/// (`docs/flight.md` names them) and what is wrong with it.
#[derive(Debug, Clone, PartialEq)]
pub struct PackageError {
    /// the fault class
    pub fault: Fault,
    /// the field, as `docs/flight.md` names it (`header`, `gains`, `observer.R`, ...)
    pub field: &'static str,
    /// what is wrong
    pub reason: alloc::string::String,
}

impl core::fmt::Display for PackageError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(
            f,
            "agent package, field {}: {} (fault {:?}, code {})",
            self.field,
            self.reason,
            self.fault,
            self.fault.code()
        )
    }
}

fn bad(
    fault: Fault,
    field: &'static str,
    reason: impl Into<alloc::string::String>,
) -> PackageError {
    PackageError {
        fault,
        field,
        reason: reason.into(),
    }
}

struct Reader<'a> {
    b: &'a [u8],
    pos: usize,
    /// the field being read, named in errors
    field: &'static str,
}

impl<'a> Reader<'a> {
    fn at(&mut self, field: &'static str) -> &mut Self {
        self.field = field;
        self
    }
    fn short(&self) -> PackageError {
        bad(
            Fault::PackageSize,
            self.field,
            "size mismatch: the package ends inside this field (an earlier size does not fit)",
        )
    }
    fn take(&mut self, n: usize) -> Result<&'a [u8], PackageError> {
        let end = self.pos.checked_add(n).ok_or_else(|| self.short())?;
        if end > self.b.len() {
            return Err(self.short());
        }
        let s = &self.b[self.pos..end];
        self.pos = end;
        Ok(s)
    }
    fn u32(&mut self) -> Result<u32, PackageError> {
        let s = self.take(4)?;
        Ok(u32::from_le_bytes([s[0], s[1], s[2], s[3]]))
    }
    fn size(&mut self, max: usize) -> Result<usize, PackageError> {
        let v = self.u32()? as usize;
        if v > max {
            return Err(bad(
                Fault::PackageSize,
                self.field,
                alloc::format!("{v} exceeds the limit {max}"),
            ));
        }
        Ok(v)
    }
    fn f64(&mut self) -> Result<f64, PackageError> {
        let s = self.take(8)?;
        let mut a = [0u8; 8];
        a.copy_from_slice(s);
        let v = f64::from_le_bytes(a);
        if v.is_finite() {
            Ok(v)
        } else {
            Err(bad(Fault::NonFinite, self.field, "NaN or infinity"))
        }
    }
    /// `n` finite f64 values; the byte count is checked before allocating.
    fn f64s(&mut self, n: usize) -> Result<Vec<f64>, PackageError> {
        let bytes = n.checked_mul(8).ok_or_else(|| self.short())?;
        if self.pos.checked_add(bytes).is_none_or(|e| e > self.b.len()) {
            return Err(self.short());
        }
        let mut v = Vec::with_capacity(n);
        for _ in 0..n {
            v.push(self.f64()?);
        }
        Ok(v)
    }
}

fn mul(a: usize, b: usize, field: &'static str) -> Result<usize, PackageError> {
    a.checked_mul(b)
        .ok_or_else(|| bad(Fault::PackageSize, field, "the declared sizes overflow"))
}

/// Parse and validate a package (see [`check_package`] for which field is wrong).
pub fn read_package(bytes: &[u8]) -> Result<AgentPackage, Fault> {
    check_package(bytes).map_err(|e| e.fault)
}

/// Parse and validate a package, naming the field at fault: every check of [`read_package`], which
/// is this function without the field.
pub fn check_package(bytes: &[u8]) -> Result<AgentPackage, PackageError> {
    use Fault::{PackageChecksum, PackageInvalid, PackageMagic, PackageSize, PackageVersion};
    if bytes.len() < HEADER_LEN + 4 {
        return Err(bad(
            PackageSize,
            "header",
            "shorter than the header and checksum",
        ));
    }
    if bytes[..8] != MAGIC {
        return Err(bad(PackageMagic, "magic", "not an rfswarm agent package"));
    }
    let version = u16::from_le_bytes([bytes[8], bytes[9]]);
    if version != 1 && version != VERSION {
        return Err(bad(
            PackageVersion,
            "version",
            alloc::format!("version {version}, this reader reads 1 and {VERSION}"),
        ));
    }
    let total = u32::from_le_bytes([bytes[12], bytes[13], bytes[14], bytes[15]]) as usize;
    if total != bytes.len() {
        return Err(bad(
            PackageSize,
            "length",
            alloc::format!(
                "size mismatch: declares {total} bytes, the buffer has {}",
                bytes.len()
            ),
        ));
    }
    let body_end = total - 4;
    let stored = u32::from_le_bytes([
        bytes[body_end],
        bytes[body_end + 1],
        bytes[body_end + 2],
        bytes[body_end + 3],
    ]);
    if crc32(&bytes[..body_end]) != stored {
        return Err(bad(PackageChecksum, "crc32", "checksum mismatch"));
    }
    let mut r = Reader {
        b: &bytes[..body_end],
        pos: HEADER_LEN,
        field: "slot",
    };
    let slot = r.size(MAX_SLOTS)?;
    let n_slots = r.at("n_slots").size(MAX_SLOTS)?;
    let n_in = r.at("n_in").size(MAX_SLOTS)?;
    let steps = r.at("steps").size(MAX_STEPS)?;
    if n_slots == 0 || slot >= n_slots {
        return Err(bad(
            PackageInvalid,
            "slot",
            "must be < n_slots (and n_slots >= 1)",
        ));
    }
    if n_in == 0 || n_in > n_slots {
        return Err(bad(PackageInvalid, "n_in", "must be in 1..=n_slots"));
    }
    if steps == 0 {
        return Err(bad(PackageInvalid, "steps", "must be >= 1"));
    }
    let dt = r.at("dt").f64()?;
    if dt <= 0.0 {
        return Err(bad(PackageInvalid, "dt", "must be > 0"));
    }
    let has_umax = r.at("u_max").u32()?;
    let umax = r.f64()?;
    let u_max = match has_umax {
        0 => None,
        1 if umax > 0.0 => Some(umax),
        _ => {
            return Err(bad(
                PackageInvalid,
                "u_max",
                "flag 0, or flag 1 and a bound > 0",
            ));
        }
    };
    let mut neighbours = Vec::with_capacity(n_in);
    r.at("neighbours");
    for _ in 0..n_in {
        let j = r.size(MAX_SLOTS)?;
        if j >= n_slots || neighbours.last().is_some_and(|&p| j <= p) {
            return Err(bad(
                PackageInvalid,
                "neighbours",
                "slots must be < n_slots and strictly ascending",
            ));
        }
        neighbours.push(j);
    }
    if !neighbours.contains(&slot) {
        return Err(bad(
            PackageInvalid,
            "neighbours",
            "must include the agent's own slot",
        ));
    }
    let gains = r.at("gains").f64s(mul(n_in, 18, "gains")?)?;
    let u_nominal = r.at("u_nominal").f64s(mul(steps, 3, "u_nominal")?)?;
    let x_nominal = r
        .at("x_nominal")
        .f64s(mul(mul(steps, n_in, "x_nominal")?, 6, "x_nominal")?)?;
    let n_form = r.at("formation").size(MAX_SLOTS)?;
    if n_form != n_slots {
        return Err(bad(
            PackageInvalid,
            "formation",
            "slot count must equal n_slots",
        ));
    }
    let formation = r.f64s(mul(mul(steps + 1, n_form, "formation")?, 3, "formation")?)?;
    // observer
    let dim_x = r.at("observer.dim_x").size(MAX_DIM)?;
    let dim_z = r.at("observer.dim_z").size(MAX_DIM)?;
    if dim_x == 0 || dim_z == 0 {
        return Err(bad(
            PackageInvalid,
            "observer.dim_x",
            "dimensions must be >= 1",
        ));
    }
    let f = r.at("observer.F").f64s(dim_x * dim_x)?;
    let q = r.at("observer.Q").f64s(dim_x * dim_x)?;
    let h = r.at("observer.H").f64s(dim_z * dim_x)?;
    let rr = r.at("observer.R").f64s(dim_z * dim_z)?;
    let p_survival = r.at("observer.p_survival").f64()?;
    let p_detection = r.at("observer.p_detection").f64()?;
    let clutter_intensity = r.at("observer.clutter_intensity").f64()?;
    let n_birth = r.at("observer.birth").size(MAX_CAPACITY)?;
    let birth_weights = r.at("observer.birth_weights").f64s(n_birth)?;
    let birth_means =
        r.at("observer.birth_means")
            .f64s(mul(n_birth, dim_x, "observer.birth_means")?)?;
    let birth_covs =
        r.at("observer.birth_covs")
            .f64s(mul(n_birth, dim_x * dim_x, "observer.birth_covs")?)?;
    let prune_threshold = r.at("observer.prune_threshold").f64()?;
    let merge_threshold = r.at("observer.merge_threshold").f64()?;
    let max_components = r.at("observer.max_components").size(MAX_CAPACITY)?;
    let max_measurements = r.at("observer.max_measurements").size(MAX_CAPACITY)?;
    let gate = r.at("observer.gate_probability").f64()?;
    let cphd = if version >= 2 {
        let clutter_rate = r.at("observer.clutter_rate").f64()?;
        let max_cardinality = r.at("observer.max_cardinality").size(MAX_CAPACITY)?;
        if clutter_rate <= 0.0 {
            return Err(bad(PackageInvalid, "observer.clutter_rate", "must be > 0"));
        }
        if max_cardinality == 0 {
            return Err(bad(
                PackageInvalid,
                "observer.max_cardinality",
                "must be >= 1",
            ));
        }
        if clutter_intensity <= 0.0 {
            return Err(bad(
                PackageInvalid,
                "observer.clutter_intensity",
                "must be > 0 for the cardinalized observer",
            ));
        }
        Some(CphdParams {
            clutter_rate,
            max_cardinality,
        })
    } else {
        None
    };
    if r.pos != body_end {
        return Err(bad(
            PackageSize,
            "crc32",
            "trailing bytes before the checksum",
        ));
    }
    let gate_probability = if gate == 0.0 { None } else { Some(gate) };
    let checks: [(bool, &'static str, &str); 8] = [
        (
            (0.0..=1.0).contains(&p_survival),
            "observer.p_survival",
            "must be in [0, 1]",
        ),
        (
            (0.0..=1.0).contains(&p_detection),
            "observer.p_detection",
            "must be in [0, 1]",
        ),
        (
            clutter_intensity >= 0.0,
            "observer.clutter_intensity",
            "must be >= 0",
        ),
        (
            prune_threshold >= 0.0,
            "observer.prune_threshold",
            "must be >= 0",
        ),
        (
            merge_threshold >= 0.0,
            "observer.merge_threshold",
            "must be >= 0",
        ),
        (
            max_components > 0,
            "observer.max_components",
            "must be >= 1",
        ),
        (
            max_measurements > 0,
            "observer.max_measurements",
            "must be >= 1",
        ),
        (
            gate_probability.is_none_or(|g| g > 0.0 && g <= 1.0),
            "observer.gate_probability",
            "must be 0 (no gate) or in (0, 1]",
        ),
    ];
    if let Some((_, field, reason)) = checks.iter().find(|c| !c.0) {
        return Err(bad(PackageInvalid, field, *reason));
    }
    if birth_weights.iter().any(|w| *w < 0.0) {
        return Err(bad(
            PackageInvalid,
            "observer.birth_weights",
            "must be >= 0",
        ));
    }
    // the matrices as the observer's model checks them: Q symmetric positive semidefinite, R
    // and every birth covariance symmetric positive definite
    let matrix = |e: crate::Error| match e {
        crate::Error::NotSymmetric { .. } => "not symmetric".into(),
        crate::Error::NotPositiveDefinite { .. } => "not symmetric positive definite".into(),
        crate::Error::InvalidValue { reason, .. } => reason,
        e => e.to_string(),
    };
    crate::phd::check_psd("Q", 0, &q, dim_x)
        .map_err(|e| bad(PackageInvalid, "observer.Q", matrix(e)))?;
    crate::mixture::check_spd("R", 0, &rr, dim_z)
        .map_err(|e| bad(PackageInvalid, "observer.R", matrix(e)))?;
    for k in 0..n_birth {
        let c = &birth_covs[k * dim_x * dim_x..(k + 1) * dim_x * dim_x];
        crate::mixture::check_spd("birth_covs", k, c, dim_x).map_err(|e| {
            bad(
                PackageInvalid,
                "observer.birth_covs",
                alloc::format!("covariance {k}: {}", matrix(e)),
            )
        })?;
    }
    Ok(AgentPackage {
        slot,
        n_slots,
        dt,
        u_max,
        neighbours,
        gains,
        u_nominal,
        x_nominal,
        formation,
        observer: ObserverParams {
            dim_x,
            dim_z,
            f,
            q,
            h,
            r: rr,
            p_survival,
            p_detection,
            clutter_intensity,
            birth_weights,
            birth_means,
            birth_covs,
            prune_threshold,
            merge_threshold,
            max_components,
            max_measurements,
            gate_probability,
            cphd,
        },
    })
}

/// Serialize a package (the inverse of [`read_package`]; the Python writer produces the same bytes).
pub fn write_package(p: &AgentPackage) -> Vec<u8> {
    let mut b = Vec::new();
    b.extend_from_slice(&MAGIC);
    let version: u16 = if p.observer.cphd.is_some() {
        VERSION
    } else {
        1
    };
    b.extend_from_slice(&version.to_le_bytes());
    b.extend_from_slice(&0u16.to_le_bytes());
    b.extend_from_slice(&0u32.to_le_bytes()); // total length, patched below
    let u32s = |b: &mut Vec<u8>, v: usize| b.extend_from_slice(&(v as u32).to_le_bytes());
    let f64s = |b: &mut Vec<u8>, v: &[f64]| {
        for x in v {
            b.extend_from_slice(&x.to_le_bytes());
        }
    };
    u32s(&mut b, p.slot);
    u32s(&mut b, p.n_slots);
    u32s(&mut b, p.neighbours.len());
    u32s(&mut b, p.horizon());
    f64s(&mut b, &[p.dt]);
    u32s(&mut b, p.u_max.is_some() as usize);
    f64s(&mut b, &[p.u_max.unwrap_or(0.0)]);
    for &j in &p.neighbours {
        u32s(&mut b, j);
    }
    f64s(&mut b, &p.gains);
    f64s(&mut b, &p.u_nominal);
    f64s(&mut b, &p.x_nominal);
    u32s(&mut b, p.n_slots);
    f64s(&mut b, &p.formation);
    let o = &p.observer;
    u32s(&mut b, o.dim_x);
    u32s(&mut b, o.dim_z);
    f64s(&mut b, &o.f);
    f64s(&mut b, &o.q);
    f64s(&mut b, &o.h);
    f64s(&mut b, &o.r);
    f64s(&mut b, &[o.p_survival, o.p_detection, o.clutter_intensity]);
    u32s(&mut b, o.birth_weights.len());
    f64s(&mut b, &o.birth_weights);
    f64s(&mut b, &o.birth_means);
    f64s(&mut b, &o.birth_covs);
    f64s(&mut b, &[o.prune_threshold, o.merge_threshold]);
    u32s(&mut b, o.max_components);
    u32s(&mut b, o.max_measurements);
    f64s(&mut b, &[o.gate_probability.unwrap_or(0.0)]);
    if let Some(c) = o.cphd {
        f64s(&mut b, &[c.clutter_rate]);
        u32s(&mut b, c.max_cardinality);
    }
    let total = (b.len() + 4) as u32;
    b[12..16].copy_from_slice(&total.to_le_bytes());
    let crc = crc32(&b);
    b.extend_from_slice(&crc.to_le_bytes());
    b
}
