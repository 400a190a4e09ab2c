//! Lane vectors: one node's block of lanes as one value, moved and computed as a whole.
//!
//! A sweep does the same arithmetic on every lane of a node. [`V`] holds a block of
//! [`W`] float64 lanes; its `+`, `-` and scalar `*` are lane-wise loops of fixed length
//! that LLVM turns into vector instructions (two AVX2 registers for 8 lanes). Every lane is
//! rounded exactly as the scalar operation: Rust never contracts into FMA or reassociates.

use std::ops::{Add, AddAssign, Mul, Sub};

/// Lanes in one block: 8 float64, a cache line.
pub const W: usize = 8;

#[derive(Clone, Copy)]
#[repr(C)]
pub struct V(pub [f64; W]);

impl V {
    #[inline(always)]
    pub fn splat(value: f64) -> V {
        V([value; W])
    }

    #[inline(always)]
    pub fn zero() -> V {
        V([0.0; W])
    }

    /// The block at element `at` of the flat storage (not bounds checked).
    #[inline(always)]
    pub unsafe fn load(state: *const f64, at: isize) -> V {
        V(std::ptr::read_unaligned(state.offset(at) as *const [f64; W]))
    }

    #[inline(always)]
    pub unsafe fn store(self, state: *mut f64, at: isize) {
        std::ptr::write_unaligned(state.offset(at) as *mut [f64; W], self.0)
    }
}

impl Add for V {
    type Output = V;
    #[inline(always)]
    fn add(self, other: V) -> V {
        let mut r = self.0;
        for i in 0..W {
            r[i] += other.0[i];
        }
        V(r)
    }
}

impl AddAssign for V {
    #[inline(always)]
    fn add_assign(&mut self, other: V) {
        *self = *self + other;
    }
}

impl Sub for V {
    type Output = V;
    #[inline(always)]
    fn sub(self, other: V) -> V {
        let mut r = self.0;
        for i in 0..W {
            r[i] -= other.0[i];
        }
        V(r)
    }
}

impl Mul<V> for f64 {
    type Output = V;
    #[inline(always)]
    fn mul(self, v: V) -> V {
        let mut r = v.0;
        for x in r.iter_mut() {
            *x *= self;
        }
        V(r)
    }
}
