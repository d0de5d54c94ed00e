//! Counter-based random numbers, identical in Rust and WGSL (`shaders/common.wgsl`).
//!
//! Every draw is a pure function of `(seed, env id, episode, draw index)`: there is no
//! state to carry, so env `i` sees the same numbers whatever the env count, the order
//! in which envs are processed, or the device. The mixer is Chris Wellons'
//! `lowbias32` integer hash (bias 0.17 on his avalanche measure), applied in a chain.
//! All arithmetic is wrapping `u32`, which WGSL and Rust define identically.
//!
//! Draw-index domains (documented in `docs/sim-model.md`):
//! - `0..1024`: scene generation at reset (objects, colours),
//! - `1024..2048`: the grasp outcome (slip noise),
//! - `4096 + 16 * t + k`: behaviour-policy draws at step `t`.

/// Start of the draw-index domain used by the grasp outcome.
pub const DRAW_GRASP: u32 = 1024;
/// Start of the draw-index domain used by behaviour policies (`+ 16 * t + k`).
pub const DRAW_POLICY: u32 = 4096;

/// Chris Wellons' lowbias32 integer hash.
#[inline]
pub fn lowbias32(mut x: u32) -> u32 {
    x ^= x >> 16;
    x = x.wrapping_mul(0x7feb_352d);
    x ^= x >> 15;
    x = x.wrapping_mul(0x846c_a68b);
    x ^= x >> 16;
    x
}

/// The per-episode stream key: mixes seed, env id and episode.
#[inline]
pub fn stream_key(seed: u64, env: u32, episode: u32) -> u32 {
    let lo = seed as u32;
    let hi = (seed >> 32) as u32;
    let mut h = lowbias32(lo ^ 0x9e37_79b9);
    h = lowbias32(h ^ hi);
    h = lowbias32(h ^ env.wrapping_mul(0x85eb_ca6b));
    lowbias32(h ^ episode.wrapping_mul(0xc2b2_ae35))
}

/// Raw 32-bit draw `index` from the stream `key`.
#[inline]
pub fn draw_u32(key: u32, index: u32) -> u32 {
    lowbias32(key ^ lowbias32(index.wrapping_add(0x632b_e5ab)))
}

/// Uniform in [0, 1) with 24 bits: exactly representable, identical on every device.
#[inline]
pub fn draw_unit(key: u32, index: u32) -> f32 {
    (draw_u32(key, index) >> 8) as f32 * (1.0 / 16_777_216.0)
}

/// Uniform in [lo, hi).
#[inline]
pub fn draw_range(key: u32, index: u32, lo: f32, hi: f32) -> f32 {
    lo + (hi - lo) * draw_unit(key, index)
}

/// Standard normal by Box-Muller from draws `index` and `index + 1`.
#[inline]
pub fn draw_normal(key: u32, index: u32) -> f32 {
    let u1 = 1.0 - draw_unit(key, index); // (0, 1]
    let u2 = draw_unit(key, index + 1);
    (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn known_answers_lowbias32() {
        // Values computed independently (Python, arbitrary precision masked to 32 bits).
        assert_eq!(lowbias32(0), 0);
        assert_eq!(lowbias32(1), 0x6889_90c0);
        assert_eq!(lowbias32(12345), 0x912e_fcf7);
    }

    #[test]
    fn unit_draws_are_uniformish_and_in_range() {
        let key = stream_key(42, 3, 7);
        let n = 100_000;
        let mut sum = 0.0f64;
        for i in 0..n {
            let u = draw_unit(key, i);
            assert!((0.0..1.0).contains(&u));
            sum += u as f64;
        }
        let mean = sum / n as f64;
        assert!((mean - 0.5).abs() < 0.005, "mean {mean}");
    }

    #[test]
    fn streams_differ_by_env_and_episode() {
        let a = stream_key(1, 0, 0);
        assert_ne!(a, stream_key(1, 1, 0));
        assert_ne!(a, stream_key(1, 0, 1));
        assert_ne!(a, stream_key(2, 0, 0));
        assert_ne!(a, stream_key(1 << 32, 0, 0));
    }
}
