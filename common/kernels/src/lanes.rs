//! Lane vectors: one node's block of lanes as one value, moved and computed as a whole.
//!
//! A sweep does the same arithmetic on every lane of a node. [`V`] holds a block of
//! [`W`] lanes of float64 or float32 ([`Real`]); its `+`, `-` and scalar `*` are lane-wise
//! loops of fixed length that LLVM turns into vector instructions (8 float64 lanes: two
//! AVX2 registers or one AVX-512; 8 float32 lanes: one AVX2 register). Every lane is
//! rounded exactly as the scalar operation: Rust never contracts into FMA or reassociates.

use std::ops::{Add, AddAssign, Mul, Sub};

/// Lanes in one block: 8, a cache line of float64 (half of one of float32).
pub const W: usize = 8;

/// The element type of a sweep's state: float64, or float32 where half the width does.
pub trait Real:
    Copy
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + AddAssign
    + Mul<V<Self>, Output = V<Self>>
{
    const ZERO: Self;
    /// −0.0: x + −0.0 is x for every x, so a sum that starts there adds nothing.
    const NEGATIVE_ZERO: Self;
    /// The nearest value of this type (a float64 right-hand side read into the lanes).
    fn of(value: f64) -> Self;
    /// The value as a float64 (the lanes written back to a float64 right-hand side).
    fn wide(self) -> f64;
}

impl Real for f64 {
    const ZERO: f64 = 0.0;
    const NEGATIVE_ZERO: f64 = -0.0;
    #[inline(always)]
    fn of(value: f64) -> f64 {
        value
    }
    #[inline(always)]
    fn wide(self) -> f64 {
        self
    }
}

impl Real for f32 {
    const ZERO: f32 = 0.0;
    const NEGATIVE_ZERO: f32 = -0.0;
    #[inline(always)]
    fn of(value: f64) -> f32 {
        value as f32
    }
    #[inline(always)]
    fn wide(self) -> f64 {
        self as f64
    }
}

#[derive(Clone, Copy)]
#[repr(C)]
pub struct V<T>(pub [T; W]);

impl<T: Real> V<T> {
    #[inline(always)]
    pub fn splat(value: T) -> V<T> {
        V([value; W])
    }

    #[inline(always)]
    pub fn zero() -> V<T> {
        V([T::ZERO; W])
    }

    /// The block at element `at` of the flat storage (not bounds checked).
    #[inline(always)]
    pub unsafe fn load(state: *const T, at: isize) -> V<T> {
        V(std::ptr::read_unaligned(state.offset(at) as *const [T; W]))
    }

    #[inline(always)]
    pub unsafe fn store(self, state: *mut T, at: isize) {
        std::ptr::write_unaligned(state.offset(at) as *mut [T; W], self.0)
    }
}

impl<T: Real> Add for V<T> {
    type Output = V<T>;
    #[inline(always)]
    fn add(self, other: V<T>) -> V<T> {
        let mut r = self.0;
        for i in 0..W {
            r[i] = r[i] + other.0[i];
        }
        V(r)
    }
}

impl<T: Real> AddAssign for V<T> {
    #[inline(always)]
    fn add_assign(&mut self, other: V<T>) {
        *self = *self + other;
    }
}

impl<T: Real> Sub for V<T> {
    type Output = V<T>;
    #[inline(always)]
    fn sub(self, other: V<T>) -> V<T> {
        let mut r = self.0;
        for i in 0..W {
            r[i] = r[i] - other.0[i];
        }
        V(r)
    }
}

macro_rules! scalar_times_block {
    ($t:ty) => {
        impl Mul<V<$t>> for $t {
            type Output = V<$t>;
            #[inline(always)]
            fn mul(self, v: V<$t>) -> V<$t> {
                let mut r = v.0;
                for x in r.iter_mut() {
                    *x *= self;
                }
                V(r)
            }
        }
    };
}

scalar_times_block!(f64);
scalar_times_block!(f32);
