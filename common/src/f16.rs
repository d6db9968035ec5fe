//! f16 ⇄ f32 conversion of whole slices, the one place the replay path converts clouds: the
//! server stores observations as f16 (on insert) and the learner turns a batch's f16 clouds back
//! into f32 (on every sample).
//!
//! On x86-64 with F16C (every x86 CPU since 2012) one loop converts 8 values per instruction;
//! elsewhere `half`'s slice conversion does it. `half` calls its F16C kernel once per 8 values
//! through a feature check, which made the conversion of a batch of 512 clouds ~2.8× slower
//! than this loop (measured on the 2-core development machine: 712 against 257 µs for 1.57 M
//! values). Rounding is the same in both: f32 → f16 rounds to nearest, ties to even.

use half::f16;
use half::slice::HalfFloatSliceExt;

/// Whether this CPU has F16C and AVX (the x86 loops' requirement; cached by std after the first call).
#[cfg(target_arch = "x86_64")]
fn has_f16c() -> bool {
    std::arch::is_x86_feature_detected!("f16c") && std::arch::is_x86_feature_detected!("avx")
}

/// `src` converted into `dst` (same length; panics otherwise).
pub fn to_f32(src: &[f16], dst: &mut [f32]) {
    assert_eq!(src.len(), dst.len(), "f16 → f32: source and destination lengths differ");
    #[cfg(target_arch = "x86_64")]
    if has_f16c() {
        // SAFETY: the CPU has F16C and AVX (checked just above); the lengths are equal.
        unsafe { x86::to_f32(src, dst) };
        return;
    }
    src.convert_to_f32_slice(dst);
}

/// `src` rounded (to nearest, ties to even) into `dst` (same length; panics otherwise).
pub fn from_f32(src: &[f32], dst: &mut [f16]) {
    assert_eq!(src.len(), dst.len(), "f32 → f16: source and destination lengths differ");
    #[cfg(target_arch = "x86_64")]
    if has_f16c() {
        // SAFETY: as in `to_f32`.
        unsafe { x86::from_f32(src, dst) };
        return;
    }
    dst.convert_from_f32_slice(src);
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use half::f16;
    use std::arch::x86_64::{
        __m128i, _MM_FROUND_TO_NEAREST_INT, _mm_loadu_si128, _mm_storeu_si128, _mm256_cvtph_ps, _mm256_cvtps_ph,
        _mm256_loadu_ps, _mm256_storeu_ps,
    };

    /// # Safety
    /// The CPU must have F16C and AVX, and `src.len() == dst.len()`.
    #[target_feature(enable = "f16c,avx")]
    pub(super) unsafe fn to_f32(src: &[f16], dst: &mut [f32]) {
        let whole = src.len() / 8 * 8;
        let (s, d) = (src.as_ptr(), dst.as_mut_ptr());
        let mut i = 0;
        while i < whole {
            // SAFETY: i + 8 <= whole <= len for both slices; unaligned loads and stores.
            unsafe {
                let v = _mm_loadu_si128(s.add(i) as *const __m128i);
                _mm256_storeu_ps(d.add(i), _mm256_cvtph_ps(v));
            }
            i += 8;
        }
        for (o, v) in dst[whole..].iter_mut().zip(&src[whole..]) {
            *o = v.to_f32();
        }
    }

    /// # Safety
    /// The CPU must have F16C and AVX, and `src.len() == dst.len()`.
    #[target_feature(enable = "f16c,avx")]
    pub(super) unsafe fn from_f32(src: &[f32], dst: &mut [f16]) {
        let whole = src.len() / 8 * 8;
        let (s, d) = (src.as_ptr(), dst.as_mut_ptr());
        let mut i = 0;
        while i < whole {
            // SAFETY: as in `to_f32`.
            unsafe {
                let v = _mm256_loadu_ps(s.add(i));
                _mm_storeu_si128(d.add(i) as *mut __m128i, _mm256_cvtps_ph::<_MM_FROUND_TO_NEAREST_INT>(v));
            }
            i += 8;
        }
        for (o, v) in dst[whole..].iter_mut().zip(&src[whole..]) {
            *o = f16::from_f32(*v);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every f16 bit pattern converts to what `half` says (NaN stays NaN), in slices whose length
    /// leaves a tail of 1..7 values after the 8-wide loop.
    #[test]
    fn every_f16_converts_as_half_does() {
        let all: Vec<f16> = (0..=u16::MAX).map(f16::from_bits).collect();
        for len in [all.len(), all.len() - 3, 7, 1, 0] {
            let src = &all[all.len() - len..];
            let mut out = vec![0.0f32; len];
            to_f32(src, &mut out);
            for (h, o) in src.iter().zip(&out) {
                let want = h.to_f32();
                assert!(
                    want.to_bits() == o.to_bits() || (want.is_nan() && o.is_nan()),
                    "{:#06x}: {want} vs {o}",
                    h.to_bits()
                );
            }
        }
    }

    /// f32 values over the whole range (every 4093rd bit pattern, and the edges: ties, the
    /// subnormals, overflow to infinity) round to the f16 `half` gives.
    #[test]
    fn f32_values_round_as_half_does() {
        let mut src: Vec<f32> = (0..=u32::MAX).step_by(4093).map(f32::from_bits).collect();
        src.extend([
            0.0,
            -0.0,
            65504.0,
            65520.0,
            -65520.0,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::MIN_POSITIVE,
            5.96e-8,
            2.98e-8,
            1.0 + 1.0 / 2048.0,
            1.0 + 3.0 / 2048.0,
            -31.9,
        ]);
        for skip in [0, 3] {
            // Lengths with different tails after the 8-wide loop; the edges are at the end.
            let src = &src[skip..];
            let mut out = vec![f16::ZERO; src.len()];
            from_f32(src, &mut out);
            for (v, o) in src.iter().zip(&out) {
                let want = f16::from_f32(*v);
                assert!(want.to_bits() == o.to_bits() || (want.is_nan() && o.is_nan()), "{v:e}: {want} vs {o}");
            }
        }
    }
}
