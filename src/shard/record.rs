//! The two record kinds a shard log adds for an exact merge, and their bytes
//! (`docs/log-format.md`, "Shard records").
//!
//! Owns the encoding: little-endian u64 counts and step indices, then IEEE-754 f64 values
//! exactly as the engine produced them (no text, no rounding), so the merge folds the very bits
//! the single-machine run folds. Decoding checks every length against the log's n and m and is
//! an [`InputError`] on anything else; it never panics on bad bytes.

use crate::engine::{BlockSegment, BlockTotals};
use crate::error::InputError;

/// Topic of the blocks' moments per time segment.
pub const TOPIC_SHARD_SEGMENTS: &str = "/shard/segments";
/// Topic of the blocks' joint checkpoint moments and sample.
pub const TOPIC_SHARD_BLOCKS: &str = "/shard/blocks";
/// Message encoding of the shard topics (schema-less channels).
pub const SHARD_ENCODING: &str = "truthsim.shard.f64le/1";

fn put_u64(out: &mut Vec<u8>, v: u64) {
    out.extend_from_slice(&v.to_le_bytes());
}

fn put_f64s(out: &mut Vec<u8>, v: &[f64]) {
    for x in v {
        out.extend_from_slice(&x.to_le_bytes());
    }
}

/// Encodes a [`BlockSegment`] into `out` (cleared first).
pub fn encode_segment(p: &BlockSegment<'_>, out: &mut Vec<u8>) {
    out.clear();
    put_u64(out, p.block as u64);
    put_u64(out, p.runs);
    put_u64(out, p.epochs.len() as u64);
    put_u64(out, p.meas_epochs.len() as u64);
    for &k in p.epochs {
        put_u64(out, k as u64);
    }
    put_f64s(out, p.mean);
    put_f64s(out, p.m2);
    for &k in p.meas_epochs {
        put_u64(out, k as u64);
    }
    put_f64s(out, p.meas_mean);
    put_f64s(out, p.meas_m2);
}

/// Encodes a [`BlockTotals`] into `out` (cleared first).
pub fn encode_totals(t: &BlockTotals<'_>, out: &mut Vec<u8>) {
    out.clear();
    put_u64(out, t.block as u64);
    put_u64(out, t.runs);
    put_u64(out, t.checkpoints as u64);
    put_u64(out, t.sample_runs as u64);
    put_u64(out, t.joint_mean.len() as u64);
    put_f64s(out, t.joint_mean);
    put_f64s(out, t.joint_m2);
    put_f64s(out, t.sample);
}

/// A decoded segment record (owned).
#[derive(Debug, Clone, PartialEq)]
pub struct SegmentRecord {
    /// See [`BlockSegment`].
    pub block: usize,
    /// Runs of the block.
    pub runs: u64,
    /// Recorded epochs.
    pub epochs: Vec<usize>,
    /// epochs × n.
    pub mean: Vec<f64>,
    /// epochs × n(n+1)/2.
    pub m2: Vec<f64>,
    /// Measurement epochs.
    pub meas_epochs: Vec<usize>,
    /// meas_epochs × m.
    pub meas_mean: Vec<f64>,
    /// meas_epochs × m(m+1)/2.
    pub meas_m2: Vec<f64>,
}

/// A decoded totals record (owned).
#[derive(Debug, Clone, PartialEq)]
pub struct TotalsRecord {
    /// See [`BlockTotals`].
    pub block: usize,
    /// Runs of the block.
    pub runs: u64,
    /// Checkpoints reached.
    pub checkpoints: usize,
    /// Runs in its sample.
    pub sample_runs: usize,
    /// c·n (or empty).
    pub joint_mean: Vec<f64>,
    /// Packed.
    pub joint_m2: Vec<f64>,
    /// sample_runs × c × n.
    pub sample: Vec<f64>,
}

impl SegmentRecord {
    /// The borrowed view the fold takes.
    pub fn view(&self) -> BlockSegment<'_> {
        BlockSegment {
            block: self.block,
            runs: self.runs,
            epochs: &self.epochs,
            mean: &self.mean,
            m2: &self.m2,
            meas_epochs: &self.meas_epochs,
            meas_mean: &self.meas_mean,
            meas_m2: &self.meas_m2,
        }
    }
}

impl TotalsRecord {
    /// The borrowed view the fold takes.
    pub fn view(&self) -> BlockTotals<'_> {
        BlockTotals {
            block: self.block,
            runs: self.runs,
            checkpoints: self.checkpoints,
            joint_mean: &self.joint_mean,
            joint_m2: &self.joint_m2,
            sample_runs: self.sample_runs,
            sample: &self.sample,
        }
    }
}

/// Reads little-endian words off a byte slice, failing (never panicking) past its end.
struct Words<'a> {
    bytes: &'a [u8],
    topic: &'static str,
}

impl Words<'_> {
    fn err(&self, what: &str) -> InputError {
        InputError::at(self.topic, format!("a damaged shard record: {what}"))
    }

    fn u64(&mut self) -> Result<u64, InputError> {
        let (head, rest) = self
            .bytes
            .split_first_chunk::<8>()
            .ok_or_else(|| self.err("it ends early"))?;
        self.bytes = rest;
        Ok(u64::from_le_bytes(*head))
    }

    fn count(&mut self, bound: u64, what: &str) -> Result<usize, InputError> {
        let v = self.u64()?;
        if v > bound {
            return Err(self.err(&format!("{what} = {v} is above {bound}")));
        }
        Ok(v as usize)
    }

    fn f64s(&mut self, len: usize) -> Result<Vec<f64>, InputError> {
        let bytes = len
            .checked_mul(8)
            .filter(|&b| b <= self.bytes.len())
            .ok_or_else(|| self.err("it ends early"))?;
        let (head, rest) = self.bytes.split_at(bytes);
        self.bytes = rest;
        Ok(head
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")))
            .collect())
    }

    fn steps(&mut self, len: usize, last: u64) -> Result<Vec<usize>, InputError> {
        let mut v = Vec::with_capacity(len.min(self.bytes.len() / 8));
        for _ in 0..len {
            let k = self.u64()?;
            if k > last || v.last().is_some_and(|&p| p as u64 >= k) {
                return Err(self.err("its epochs are not ascending steps of the run"));
            }
            v.push(k as usize);
        }
        Ok(v)
    }

    fn done(&self) -> Result<(), InputError> {
        if self.bytes.is_empty() {
            Ok(())
        } else {
            Err(self.err(&format!("{} bytes too many", self.bytes.len())))
        }
    }
}

/// Decodes a `/shard/segments` record of an n-state, m-measurement log over `steps` steps.
///
/// # Errors
/// Lengths that do not fit n, m and the steps, or bytes left over.
pub fn decode_segment(
    bytes: &[u8],
    n: usize,
    m: usize,
    steps: u64,
) -> Result<SegmentRecord, InputError> {
    let mut w = Words {
        bytes,
        topic: TOPIC_SHARD_SEGMENTS,
    };
    let block = w.count(u64::MAX >> 8, "block")?;
    let runs = w.count(256, "runs")? as u64;
    let ne = w.count(steps + 1, "epochs")?;
    let nm = w.count(steps + 1, "measurement epochs")?;
    let epochs = w.steps(ne, steps)?;
    let mean = w.f64s(ne * n)?;
    let m2 = w.f64s(ne * n * (n + 1) / 2)?;
    let meas_epochs = w.steps(nm, steps)?;
    let meas_mean = w.f64s(nm * m)?;
    let meas_m2 = w.f64s(nm * m * (m + 1) / 2)?;
    w.done()?;
    Ok(SegmentRecord {
        block,
        runs,
        epochs,
        mean,
        m2,
        meas_epochs,
        meas_mean,
        meas_m2,
    })
}

/// Decodes a `/shard/blocks` record of an n-state log with `checkpoints` checkpoints.
///
/// # Errors
/// Lengths that do not fit, or bytes left over.
pub fn decode_totals(
    bytes: &[u8],
    n: usize,
    checkpoints: usize,
) -> Result<TotalsRecord, InputError> {
    let mut w = Words {
        bytes,
        topic: TOPIC_SHARD_BLOCKS,
    };
    let block = w.count(u64::MAX >> 8, "block")?;
    let runs = w.count(256, "runs")? as u64;
    let reached = w.count(checkpoints as u64, "checkpoints")?;
    let sample_runs = w.count(runs, "sample runs")?;
    let cn = reached * n;
    let joint_len = w.u64()?;
    if joint_len != 0 && joint_len != cn as u64 {
        return Err(w.err("its joint moments do not fit the checkpoints"));
    }
    let joint_len = joint_len as usize;
    let joint_mean = w.f64s(joint_len)?;
    let joint_m2 = w.f64s(joint_len * (joint_len + 1) / 2)?;
    let sample = w.f64s(if joint_len == 0 { 0 } else { sample_runs * cn })?;
    w.done()?;
    Ok(TotalsRecord {
        block,
        runs,
        checkpoints: reached,
        sample_runs,
        joint_mean,
        joint_m2,
        sample,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn records_round_trip_bit_for_bit_and_bad_bytes_are_errors() {
        let seg = SegmentRecord {
            block: 7,
            runs: 256,
            epochs: vec![3, 4],
            mean: vec![0.1, -2.5e-300, f64::MIN_POSITIVE, 1.0 / 3.0],
            m2: vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
            meas_epochs: vec![4],
            meas_mean: vec![0.7],
            meas_m2: vec![0.2],
        };
        let mut bytes = Vec::new();
        encode_segment(&seg.view(), &mut bytes);
        let back = decode_segment(&bytes, 2, 1, 10).unwrap();
        assert_eq!(back, seg);
        assert!(
            back.mean
                .iter()
                .zip(&seg.mean)
                .all(|(a, b)| a.to_bits() == b.to_bits())
        );
        for cut in [0, 7, 8, bytes.len() - 1] {
            assert!(decode_segment(&bytes[..cut], 2, 1, 10).is_err());
        }
        assert!(decode_segment(&bytes, 3, 1, 10).is_err());
        assert!(decode_segment(&bytes, 2, 1, 3).is_err());
        let tot = TotalsRecord {
            block: 1,
            runs: 3,
            checkpoints: 2,
            sample_runs: 1,
            joint_mean: vec![1.0, 2.0],
            joint_m2: vec![1.0, 0.5, 2.0],
            sample: vec![0.25, -0.5],
        };
        encode_totals(&tot.view(), &mut bytes);
        assert_eq!(decode_totals(&bytes, 1, 2).unwrap(), tot);
        assert!(decode_totals(&bytes, 1, 1).is_err());
        assert!(decode_totals(&bytes[..bytes.len() - 8], 1, 2).is_err());
    }
}
