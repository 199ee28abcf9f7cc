//! Faults on demand for reliability tests: corrupted bytes, dropped and truncated frames,
//! garbage bursts, misidentified stars, and whole fields that are wrong: ids shifted along the
//! exposure's own star list, or a mirrored field (x flipped). (Closing and reopening the port is done by the
//! emulator loop, since it is about the port, not the bytes.)
//!
//! Each kind of decision draws from its own seeded substream, so enabling one fault does not
//! change which exposures another fault hits.

use stu_hil::support::rng::SimRng;
use stu_protocols::can::CanFrame;
use stu_protocols::Star;

use crate::cli::FaultConfig;

/// What happened to one exposure's frame on its way out.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FrameFaults {
    /// Not sent at all.
    pub dropped: bool,
    /// Cut short.
    pub truncated: bool,
    /// Random bytes (CAN: frames) sent before it.
    pub garbage: usize,
    /// Bytes (CAN: data bytes) with a flipped bit.
    pub corrupted: usize,
}

impl FrameFaults {
    /// `none`, or the faults joined with `+` (`garbage`, `dropped`, `truncated`, `corrupted`),
    /// as in the truth CSV's `fault` column.
    pub fn label(&self) -> String {
        let mut parts = Vec::new();
        if self.garbage > 0 {
            parts.push("garbage");
        }
        if self.dropped {
            parts.push("dropped");
        }
        if self.truncated {
            parts.push("truncated");
        }
        if self.corrupted > 0 {
            parts.push("corrupted");
        }
        if parts.is_empty() {
            "none".into()
        } else {
            parts.join("+")
        }
    }
}

/// The fault injector.
pub struct Faults {
    config: FaultConfig,
    drop_rng: SimRng,
    truncate_rng: SimRng,
    garbage_rng: SimRng,
    corrupt_rng: SimRng,
    misid_rng: SimRng,
}

impl Faults {
    /// An injector with the given rates and seed.
    pub fn new(config: FaultConfig, seed: u64) -> Self {
        Self {
            config,
            drop_rng: SimRng::substream(seed, 0xD809),
            truncate_rng: SimRng::substream(seed, 0x7A0C),
            garbage_rng: SimRng::substream(seed, 0x6A2B),
            corrupt_rng: SimRng::substream(seed, 0xC022),
            misid_rng: SimRng::substream(seed, 0x3151),
        }
    }

    /// For one star: `Some(index)` of a catalogue entry to report instead (a misidentification)
    /// when the fault fires; `catalog_len` is the catalogue size.
    pub fn misidentify(&mut self, catalog_len: usize) -> Option<usize> {
        if self.config.misid_rate > 0.0
            && catalog_len > 1
            && self.misid_rng.chance(self.config.misid_rate)
        {
            Some(self.misid_rng.below(catalog_len as u64) as usize)
        } else {
            None
        }
    }

    /// Whole-field faults on one exposure's stars, in place: ids shifted by `--id-shift`
    /// places along the list (wrapping), x mirrored with `--mirror-x`. Deterministic.
    pub fn apply_field(&self, stars: &mut [Star]) {
        let n = stars.len();
        let shift = self.config.id_shift % n.max(1);
        if shift > 0 {
            let ids: Vec<u32> = stars.iter().map(|s| s.hip).collect();
            for (i, star) in stars.iter_mut().enumerate() {
                star.hip = ids[(i + shift) % n];
            }
        }
        if self.config.mirror_x {
            for star in stars.iter_mut() {
                star.x_px = -star.x_px;
            }
        }
    }

    fn decide(&mut self, len: usize) -> (FrameFaults, usize) {
        let c = &self.config;
        let mut f = FrameFaults::default();
        if c.garbage_rate > 0.0 && self.garbage_rng.chance(c.garbage_rate) {
            f.garbage = 1 + self.garbage_rng.below(c.garbage_max as u64) as usize;
        }
        f.dropped = c.drop_rate > 0.0 && self.drop_rng.chance(c.drop_rate);
        let mut keep = len;
        if !f.dropped
            && len > 1
            && c.truncate_rate > 0.0
            && self.truncate_rng.chance(c.truncate_rate)
        {
            f.truncated = true;
            keep = 1 + self.truncate_rng.below((len - 1) as u64) as usize;
        }
        (f, keep)
    }

    /// Apply the byte-stream faults to one encoded frame, appending what goes on the wire.
    pub fn apply_bytes(&mut self, frame: &[u8], out: &mut Vec<u8>) -> FrameFaults {
        let (mut f, keep) = self.decide(frame.len());
        for _ in 0..f.garbage {
            out.push(self.garbage_rng.next_u64() as u8);
        }
        if f.dropped {
            return f;
        }
        let start = out.len();
        out.extend_from_slice(frame.get(..keep).unwrap_or(frame));
        if self.config.corrupt_rate > 0.0 {
            for b in out.iter_mut().skip(start) {
                if self.corrupt_rng.chance(self.config.corrupt_rate) {
                    *b ^= 1 << self.corrupt_rng.below(8);
                    f.corrupted += 1;
                }
            }
        }
        f
    }

    /// Apply the faults to one exposure's CAN frames: garbage frames (random 29-bit identifiers
    /// and data), dropped exposure, truncation (trailing frames lost), corrupted data bytes.
    pub fn apply_can(&mut self, frames: &[CanFrame], out: &mut Vec<CanFrame>) -> FrameFaults {
        let (mut f, keep) = self.decide(frames.len());
        for _ in 0..f.garbage {
            let rng = &mut self.garbage_rng;
            let id = (rng.next_u64() as u32) & 0x1FFF_FFFF;
            let len = rng.below(9) as usize;
            let bytes = rng.next_u64().to_be_bytes();
            if let Ok(frame) = CanFrame::new_extended(id, bytes.get(..len).unwrap_or(&[])) {
                out.push(frame);
            }
        }
        if f.dropped {
            return f;
        }
        for frame in frames.iter().take(keep) {
            let mut data = [0u8; 8];
            let n = frame.data().len();
            if let Some(d) = data.get_mut(..n) {
                d.copy_from_slice(frame.data());
            }
            let mut changed = false;
            if self.config.corrupt_rate > 0.0 {
                for b in data.iter_mut().take(n) {
                    if self.corrupt_rng.chance(self.config.corrupt_rate) {
                        *b ^= 1 << self.corrupt_rng.below(8);
                        f.corrupted += 1;
                        changed = true;
                    }
                }
            }
            let rebuilt = if changed {
                CanFrame::new_extended(frame.id(), data.get(..n).unwrap_or(&[])).ok()
            } else {
                None
            };
            out.push(rebuilt.unwrap_or(*frame));
        }
        f
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn no_faults_is_a_passthrough() {
        let mut f = Faults::new(FaultConfig::default(), 7);
        let mut out = Vec::new();
        let r = f.apply_bytes(b"\xC0abc\xC0", &mut out);
        assert_eq!(r.label(), "none");
        assert_eq!(out, b"\xC0abc\xC0");
    }

    #[test]
    fn field_faults_shift_ids_along_the_list_and_mirror_x() {
        let star = |hip, x_px| Star {
            hip,
            x_px,
            y_px: 1.5,
            mag: 4.0,
        };
        let mut stars = vec![star(10, 1.0), star(20, -2.0), star(30, 3.0)];
        let cfg = FaultConfig {
            id_shift: 1,
            mirror_x: true,
            ..FaultConfig::default()
        };
        Faults::new(cfg, 1).apply_field(&mut stars);
        let seen: Vec<(u32, f64, f64)> = stars.iter().map(|s| (s.hip, s.x_px, s.y_px)).collect();
        assert_eq!(seen, [(20, -1.0, 1.5), (30, 2.0, 1.5), (10, -3.0, 1.5)]);
        let mut one = vec![star(7, 5.0)];
        let shift_only = FaultConfig {
            id_shift: 1,
            ..FaultConfig::default()
        };
        Faults::new(shift_only, 1).apply_field(&mut one);
        assert_eq!((one[0].hip, one[0].x_px), (7, 5.0));
    }

    #[test]
    fn truncation_keeps_a_proper_prefix() {
        let cfg = FaultConfig {
            truncate_rate: 1.0,
            garbage_max: 1,
            ..FaultConfig::default()
        };
        let mut f = Faults::new(cfg, 7);
        for _ in 0..50 {
            let mut out = Vec::new();
            let r = f.apply_bytes(b"0123456789", &mut out);
            assert!(r.truncated);
            assert!(!out.is_empty() && out.len() < 10);
            assert_eq!(&b"0123456789"[..out.len()], &out[..]);
        }
    }
}
