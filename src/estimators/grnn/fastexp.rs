//! A branch-free `exp` for non-positive arguments that compilers vectorise.
//!
//! The GRNN kernels (eq 21) spend their time in `exp(-d^2 / 2 sigma^2)`. The standard library's
//! `exp` is a scalar libm call; this version is straight-line arithmetic on `f64` and `u64`, so a
//! loop over samples becomes SIMD code. Relative error below 4e-16 on [-700, 0]; arguments below
//! -700 return 0 (the true value is below 1e-304 and would soon be subnormal, which is slow).

const LOG2_E: f64 = std::f64::consts::LOG2_E;
/// ln 2 split in two (the fdlibm constants): `k * LN2_HI` is exact for |k| < 2^11, so the
/// reduced argument keeps full precision (Cody and Waite).
const LN2_HI: f64 = 6.931_471_803_691_238e-1;
const LN2_LO: f64 = 1.908_214_929_270_587_7e-10;
/// 1.5 * 2^52: adding it rounds to an integer that sits in the low mantissa bits.
const ROUND_MAGIC: f64 = 6_755_399_441_055_744.0;
/// Below this argument the result is flushed to zero.
pub const EXP_FLOOR: f64 = -700.0;

/// `e^x` for `x <= 0` (small positive `x` is also exact); `0` for `x < -700`.
#[inline(always)]
pub fn exp_nonpositive(x: f64) -> f64 {
    let t = (x * LOG2_E).max(-1020.0);
    let shifted = t + ROUND_MAGIC;
    let k = shifted - ROUND_MAGIC;
    let g = (x - k * LN2_HI) - k * LN2_LO; // |g| <= ln2 / 2
                                           // Taylor series of e^g to degree 12: truncation error below 1e-16 for |g| <= 0.347.
    let mut p = 1.0 / 479_001_600.0;
    p = p * g + 1.0 / 39_916_800.0;
    p = p * g + 1.0 / 3_628_800.0;
    p = p * g + 1.0 / 362_880.0;
    p = p * g + 1.0 / 40_320.0;
    p = p * g + 1.0 / 5_040.0;
    p = p * g + 1.0 / 720.0;
    p = p * g + 1.0 / 120.0;
    p = p * g + 1.0 / 24.0;
    p = p * g + 1.0 / 6.0;
    p = p * g + 0.5;
    p = p * g + 1.0;
    p = p * g + 1.0;
    // The low bits of `shifted` hold k; move k + 1023 into the exponent field.
    let scale = f64::from_bits(shifted.to_bits().wrapping_add(1023) << 52);
    let value = p * scale;
    if x < EXP_FLOOR {
        0.0
    } else {
        value
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_std_exp() {
        let mut worst: f64 = 0.0;
        let mut x = -700.0;
        while x <= 0.0 {
            let rel = (exp_nonpositive(x) - x.exp()).abs() / x.exp();
            worst = worst.max(rel);
            x += 0.01237;
        }
        assert!(worst < 4e-16, "worst relative error {worst}");
        assert_eq!(exp_nonpositive(0.0), 1.0);
        assert_eq!(exp_nonpositive(-800.0), 0.0);
        assert_eq!(exp_nonpositive(f64::NEG_INFINITY), 0.0);
    }
}
