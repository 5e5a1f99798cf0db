//! A tiny deterministic PRNG (SplitMix64) and hash helpers: the same seed gives the same world
//! on every machine, with no dependency whose stream could change between versions.

#[derive(Debug, Clone)]
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Rng(seed ^ 0x9E37_79B9_7F4A_7C15)
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        mix64(self.0)
    }
    /// Uniform in [0, 1).
    pub fn f32(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32
    }
    pub fn range(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * self.f32()
    }
    /// Uniform integer in [0, n).
    pub fn below(&mut self, n: u32) -> u32 {
        (((self.next_u64() >> 32) * n as u64) >> 32) as u32
    }
    pub fn chance(&mut self, p: f32) -> bool {
        self.f32() < p
    }
    /// Approximately standard normal (sum of uniforms; cheap and deterministic).
    pub fn normal(&mut self) -> f32 {
        (self.f32() + self.f32() + self.f32() + self.f32() - 2.0) * 1.732
    }
}

pub fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Hash of two integer cell coordinates to [0, 1).
#[inline]
pub fn hash2(x: i32, y: i32, salt: u32) -> f32 {
    let mut h = (x as u32).wrapping_mul(0x8DA6_B343)
        ^ (y as u32).wrapping_mul(0xD816_3841)
        ^ salt.wrapping_mul(0xCB1A_B31F);
    h ^= h >> 15;
    h = h.wrapping_mul(0x2C1B_3C6D);
    h ^= h >> 12;
    h = h.wrapping_mul(0x297A_2D39);
    h ^= h >> 15;
    (h >> 8) as f32 * (1.0 / 16_777_216.0)
}

/// `floor` without a libm call (the baseline x86-64 target has no SSE4.1 `roundps`).
/// Below 2^22 in magnitude, adding and removing 1.5 * 2^23 rounds to an integer in two adds
/// (cheaper than Rust's saturating float-to-int cast); beyond that, floats are integers anyway
/// or the cast handles them.
#[inline]
pub fn ffloor(x: f32) -> f32 {
    const MAGIC: f32 = 12_582_912.0;
    if x.abs() < 4_194_304.0 {
        let t = (x + MAGIC) - MAGIC;
        if t > x {
            t - 1.0
        } else {
            t
        }
    } else if x.abs() >= 8_388_608.0 || x.is_nan() {
        // Already an integer (or not a number).
        x
    } else {
        let t = x as i32 as f32;
        if t > x {
            t - 1.0
        } else {
            t
        }
    }
}

/// `x` clamped to `[0, max]` as an index. Cheaper than `as usize` (which saturates and checks
/// for NaN) because the clamp already did that work.
#[inline]
pub fn index(x: f32, max: usize) -> usize {
    let y = x.max(0.0).min(max as f32);
    // SAFETY: `max`/`min` return the non-NaN operand, so `y` is finite, non-negative and at most
    // `max` (callers pass table lengths far below 2^24, exactly representable in f32).
    unsafe { y.to_int_unchecked::<u32>() as usize }
}

/// Smooth value noise in [0, 1) on a unit grid.
#[inline]
pub fn value_noise(x: f32, y: f32, salt: u32) -> f32 {
    let xf = ffloor(x);
    let yf = ffloor(y);
    let (xi, yi) = (xf as i32, yf as i32);
    let (tx, ty) = (x - xf, y - yf);
    let sx = tx * tx * (3.0 - 2.0 * tx);
    let sy = ty * ty * (3.0 - 2.0 * ty);
    let a = hash2(xi, yi, salt);
    let b = hash2(xi + 1, yi, salt);
    let c = hash2(xi, yi + 1, salt);
    let d = hash2(xi + 1, yi + 1, salt);
    let top = a + (b - a) * sx;
    let bot = c + (d - c) * sx;
    top + (bot - top) * sy
}

/// FNV-1a over bytes, for frame hashes in tests and logs.
pub fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn floor_and_index_match_std() {
        for &x in &[
            -3.5f32,
            -3.0,
            -0.2,
            0.0,
            0.7,
            2.0,
            1e5 + 0.5,
            -1e5 - 0.5,
            5e6,
            -5e6,
            1e20,
        ] {
            assert_eq!(ffloor(x), x.floor(), "floor({x})");
        }
        assert_eq!(index(f32::NAN, 10), 0);
        assert_eq!(index(-4.0, 10), 0);
        assert_eq!(index(3.9, 10), 3);
        assert_eq!(index(1e30, 10), 10);
    }

    #[test]
    fn stream_is_stable_and_in_range() {
        let mut a = Rng::new(7);
        let mut b = Rng::new(7);
        for _ in 0..1000 {
            let x = a.f32();
            assert_eq!(x.to_bits(), b.f32().to_bits());
            assert!((0.0..1.0).contains(&x));
            assert!(a.below(5) < 5);
            b.below(5);
        }
        let n = value_noise(3.3, -2.7, 1);
        assert!((0.0..1.0).contains(&n));
    }
}
