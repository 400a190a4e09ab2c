//! The sweeps: eq. (3) run along the printing path over a tile's lane storage.
//!
//! Forward: state ← 𝒜 state + ℬ volumes. Backward: out += ℬᵀ state, then state ← 𝒜ᵀ state
//! (the path run backwards: at step k first B_kᵀ μ, then μ ← A_k μ). One body serves both
//! directions, compiled once for each with the direction a constant, so they stay each
//! other's exact transpose. See `inkjet/model/sweep.py` for the storage and the step kinds.
//!
//! Each step takes one of three paths. *Inner*: flow radius 1 and a 5 × 5 stencil centred
//! on the nozzle, wholly in the tile; the 3 × 3 window around the nozzle is loaded once,
//! held in registers between the droplet and the flow, and stored once. *Edge*: the same
//! near the tile's border, each point and side tested. *General*: anything else, bounds
//! checked, the flow on a window of any radius. All three add the same terms in the same
//! order, so they give the same bits.

use crate::lanes::{Real, V, W};

pub const INNER: i8 = 1;
pub const EDGE: i8 = 2;

/// The stencil size the inner and edge paths unroll for: the model's droplet is 5 × 5.
const COMMON: isize = 5;

/// One tile's steps and storage, as the kernels read them (tile-local node numbers).
pub struct Steps<T> {
    pub row0: isize,
    pub rows: isize,
    pub col0: isize,
    pub cols: isize,
    pub radius: isize,
    pub count: isize,
    pub nozzle_x: *const i64,
    pub nozzle_y: *const i64,
    pub commanded: *const i64,
    pub centre_x: *const i64,
    pub centre_y: *const i64,
    pub stencil_of: *const i64,
    pub stencils: *const T,
    pub size: isize,
    pub weights: *const T,
    pub kh: *const T,
    pub kv: *const T,
    pub kind: *const i8,
    pub corner: *const i64,
}

/// The storage and the lanes a sweep reads and writes.
pub struct Lanes<T> {
    /// Flat storage: node n's lanes are elements [n · step, n · step + lanes).
    pub state: *mut T,
    /// Elements per node in the storage (whole blocks of W).
    pub step: isize,
    /// Right-hand sides: (nodes, lanes) by strides, volumes (forward) or out (backward).
    pub rows: *mut f64,
    pub row_stride: isize,
    pub lane_stride: isize,
    pub lanes: isize,
}

impl<T: Real> Lanes<T> {
    /// Row `row`'s lanes [offset, offset + used) as a block, +0.0 past `used`.
    #[inline(always)]
    unsafe fn get(&self, row: isize, offset: isize, used: isize) -> V<T> {
        let mut v = V::zero();
        let first = self
            .rows
            .offset(row * self.row_stride + offset * self.lane_stride);
        for lane in 0..used as usize {
            v.0[lane] = T::of(*first.offset(lane as isize * self.lane_stride));
        }
        v
    }

    #[inline(always)]
    unsafe fn put(&self, row: isize, offset: isize, used: isize, value: V<T>) {
        let first = self
            .rows
            .offset(row * self.row_stride + offset * self.lane_stride);
        for lane in 0..used as usize {
            *first.offset(lane as isize * self.lane_stride) = value.0[lane].wide();
        }
    }
}

/// Runs the sweep; `general` sends every step down the general path.
pub unsafe fn sweep<T: Real>(steps: &Steps<T>, lanes: &Lanes<T>, backward: bool, general: bool) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx512f") {
            return if backward {
                sweep_avx512::<T, true>(steps, lanes, general)
            } else {
                sweep_avx512::<T, false>(steps, lanes, general)
            };
        }
        if std::is_x86_feature_detected!("avx2") {
            return if backward {
                sweep_avx2::<T, true>(steps, lanes, general)
            } else {
                sweep_avx2::<T, false>(steps, lanes, general)
            };
        }
    }
    if backward {
        run::<T, true>(steps, lanes, general)
    } else {
        run::<T, false>(steps, lanes, general)
    }
}

/// A block of eight lanes is one vector value: a zmm register of float64, a ymm of float32.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn sweep_avx512<T: Real, const BACKWARD: bool>(
    steps: &Steps<T>,
    lanes: &Lanes<T>,
    general: bool,
) {
    run::<T, BACKWARD>(steps, lanes, general)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn sweep_avx2<T: Real, const BACKWARD: bool>(
    steps: &Steps<T>,
    lanes: &Lanes<T>,
    general: bool,
) {
    run::<T, BACKWARD>(steps, lanes, general)
}

#[inline(always)]
unsafe fn run<T: Real, const BACKWARD: bool>(s: &Steps<T>, lanes: &Lanes<T>, general: bool) {
    let step = lanes.step;
    let line = s.cols * step; // to the next row's block
    let (row1, col1) = (s.row0 + s.rows - 1, s.col0 + s.cols - 1);
    let size = s.size;
    let r = s.radius;
    let mut flux = vec![V::<T>::zero(); (2 * (2 * r + 1) * (2 * r) + 1) as usize];
    let state = lanes.state;
    let mut offset = 0;
    while offset < lanes.lanes {
        let used = (lanes.lanes - offset).min(W as isize);
        for i in 0..s.count {
            let k = if BACKWARD { s.count - 1 - i } else { i };
            let st = *s.stencil_of.offset(k);
            let weight = *s.weights.offset(k);
            let commanded = *s.commanded.offset(k) as isize;
            let droplet = if BACKWARD {
                V::zero()
            } else {
                weight * lanes.get(commanded, offset, used)
            };
            let kind = if general { 0 } else { *s.kind.offset(k) };
            // The stencil's first node, tile-local (`corner`), and its place; a held step's
            // stencil is of the common size, so `size` is COMMON there.
            let corner = *s.corner.offset(k) as isize;
            let y0 = *s.centre_y.offset(k) as isize - size / 2;
            let x0 = *s.centre_x.offset(k) as isize - size / 2;
            let place = Place {
                first: corner * step + offset,
                y0,
                x0,
                row0: s.row0,
                row1,
                col0: s.col0,
                col1,
                line,
                step,
            };
            let pushed = if kind == INNER {
                held_step::<T, BACKWARD, true>(s, state, droplet, st, corner, &place)
            } else if kind == EDGE {
                held_step::<T, BACKWARD, false>(s, state, droplet, st, corner, &place)
            } else {
                let whole = !general
                    && s.row0 <= y0
                    && y0 + size <= row1 + 1
                    && s.col0 <= x0
                    && x0 + size <= col1 + 1;
                let mut pushed = droplet;
                if BACKWARD {
                    pushed = droplet_step::<T, true>(s, state, V::zero(), whole, st, &place);
                }
                let (cx, cy) = (
                    *s.nozzle_x.offset(k) as isize,
                    *s.nozzle_y.offset(k) as isize,
                );
                let (left, right) = ((cx - r).max(s.col0), (cx + r).min(col1));
                let (top, bottom) = ((cy - r).max(s.row0), (cy + r).min(row1));
                if r == 1 && right - left == 2 && bottom - top == 2 && !general {
                    let node = (top - s.row0) * s.cols + left - s.col0;
                    flow_3x3(s, state, node, step, offset);
                } else {
                    flow(s, state, &mut flux, left, right, top, bottom, step, offset);
                }
                if !BACKWARD {
                    pushed = droplet_step::<T, false>(s, state, droplet, whole, st, &place);
                }
                pushed
            };
            if BACKWARD {
                let earlier = lanes.get(commanded, offset, used);
                lanes.put(commanded, offset, used, earlier + weight * pushed);
            }
        }
        offset += W as isize;
    }
}

/// Where a stencil lies: its first node (y0, x0), that node's block at element `first`,
/// the tile's rows [row0, row1] and columns [col0, col1], and the elements to the next
/// row's block (`line`) and the next column's (`step`).
struct Place {
    first: isize,
    y0: isize,
    x0: isize,
    row0: isize,
    row1: isize,
    col0: isize,
    col1: isize,
    line: isize,
    step: isize,
}

/// Forward: state += stencil ⊗ droplet (B_k u_k). Backward: stencilᵀ state (B_kᵀ μ).
/// A whole stencil of the common size runs with its size a constant.
#[inline(always)]
unsafe fn droplet_step<T: Real, const BACKWARD: bool>(
    s: &Steps<T>,
    state: *mut T,
    droplet: V<T>,
    whole: bool,
    st: i64,
    p: &Place,
) -> V<T> {
    let held = [V::<T>::zero(); 9];
    if whole && s.size == COMMON {
        stencil::<T, BACKWARD, true, false>(s, state, droplet, st, COMMON, p, &held)
    } else if whole {
        stencil::<T, BACKWARD, true, false>(s, state, droplet, st, s.size, p, &held)
    } else {
        stencil::<T, BACKWARD, false, false>(s, state, droplet, st, s.size, p, &held)
    }
}

/// The droplet of a `size` × `size` stencil (a constant where inlined with one).
///
/// B_kᵀ μ is summed in a fixed order that is not one chain: each row of the stencil left
/// to right, the even rows' sums and the odd rows' in turn, then the two. A term outside
/// the tile is left out of its row, so a whole stencil gives the same bits with and
/// without the range tests. `CENTRED`: the 3 × 3 blocks around the centre are `held`, not
/// loaded (the same values).
#[inline(always)]
unsafe fn stencil<T: Real, const BACKWARD: bool, const WHOLE: bool, const CENTRED: bool>(
    s: &Steps<T>,
    state: *mut T,
    droplet: V<T>,
    st: i64,
    size: isize,
    p: &Place,
    held: &[V<T>; 9],
) -> V<T> {
    let half = size / 2;
    let weights = s.stencils.offset(st as isize * s.size * s.size);
    let mut even = V::splat(T::NEGATIVE_ZERO); // −0.0 + x is x for every x: the sums start there
    let mut odd = V::splat(T::NEGATIVE_ZERO);
    for dy in 0..size {
        let mut row = V::splat(T::NEGATIVE_ZERO);
        if WHOLE || (p.row0 <= p.y0 + dy && p.y0 + dy <= p.row1) {
            for dx in 0..size {
                if WHOLE || (p.col0 <= p.x0 + dx && p.x0 + dx <= p.col1) {
                    let w = *weights.offset(dy * s.size + dx);
                    let a = p.first + dy * p.line + dx * p.step;
                    let value = if CENTRED && (dy - half).abs() <= 1 && (dx - half).abs() <= 1 {
                        held[(3 * (dy - half + 1) + dx - half + 1) as usize]
                    } else {
                        V::load(state, a)
                    };
                    if BACKWARD {
                        row += w * value;
                    } else {
                        (value + w * droplet).store(state, a);
                    }
                }
            }
        }
        if dy % 2 == 0 {
            even += row;
        } else {
            odd += row;
        }
    }
    if BACKWARD {
        even + odd
    } else {
        droplet
    }
}

/// An inner (`WHOLE`) or an edge step: as the general path, but the 3 × 3 window's blocks,
/// the stencil's centre, are loaded once and stored once, and held in registers between
/// the droplet and the flow. An edge step's stencil and window are clipped to the tile;
/// `corner` is the stencil's first node (tile-local), whose block `p.first` is; an inner
/// step reads only `first`, `line` and `step` of its place `p`.
#[inline(always)]
unsafe fn held_step<T: Real, const BACKWARD: bool, const WHOLE: bool>(
    s: &Steps<T>,
    state: *mut T,
    droplet: V<T>,
    st: i64,
    corner: isize,
    p: &Place,
) -> V<T> {
    let half = COMMON / 2;
    let sides = Sides {
        top: WHOLE || p.row0 < p.y0 + half,
        bottom: WHOLE || p.y0 + half < p.row1,
        left: WHOLE || p.col0 < p.x0 + half,
        right: WHOLE || p.x0 + half < p.col1,
    };
    let (line, step) = (p.line, p.step);
    let centre = p.first + half * (line + step); // the window's centre block
    let held = window(state, centre, line, step, &sides);
    let node = corner + (half - 1) * (s.cols + 1); // the window's first node
    if BACKWARD {
        let pushed = stencil::<T, true, WHOLE, true>(s, state, droplet, st, COMMON, p, &held);
        let flowed = flowed(s, &held, node, &sides);
        put_window(state, centre, line, step, &flowed, &sides);
        return pushed;
    }
    let flowed = flowed(s, &held, node, &sides);
    stencil::<T, false, WHOLE, true>(s, state, droplet, st, COMMON, p, &flowed)
}

/// Which sides of a 3 × 3 window lie in the tile.
struct Sides {
    top: bool,
    bottom: bool,
    left: bool,
    right: bool,
}

/// The 3 × 3 blocks around the block at element `centre`, row by row; a side outside the
/// tile loads the centre's row or column again (in the storage, and never used).
#[inline(always)]
unsafe fn window<T: Real>(
    state: *mut T,
    centre: isize,
    line: isize,
    step: isize,
    sides: &Sides,
) -> [V<T>; 9] {
    let up = if sides.top { line } else { 0 };
    let down = if sides.bottom { line } else { 0 };
    let back = if sides.left { step } else { 0 };
    let on = if sides.right { step } else { 0 };
    let (a0, a2) = (centre - up, centre + down);
    [
        V::load(state, a0 - back),
        V::load(state, a0),
        V::load(state, a0 + on),
        V::load(state, centre - back),
        V::load(state, centre),
        V::load(state, centre + on),
        V::load(state, a2 - back),
        V::load(state, a2),
        V::load(state, a2 + on),
    ]
}

/// Stores what [`window`] loads, the blocks in the tile only.
#[inline(always)]
unsafe fn put_window<T: Real>(
    state: *mut T,
    centre: isize,
    line: isize,
    step: isize,
    blocks: &[V<T>; 9],
    sides: &Sides,
) {
    for i in 0..3 {
        if (i != 0 || sides.top) && (i != 2 || sides.bottom) {
            for j in 0..3 {
                if (j != 0 || sides.left) && (j != 2 || sides.right) {
                    blocks[(3 * i + j) as usize]
                        .store(state, centre + (i - 1) * line + (j - 1) * step);
                }
            }
        }
    }
}

/// K of the link at element `at`, read only if it is `inside` the tile.
#[inline(always)]
unsafe fn link<T: Real>(k: *const T, at: isize, inside: bool) -> T {
    if inside {
        *k.offset(at)
    } else {
        T::ZERO
    }
}

#[inline(always)]
fn plus<T: Real>(value: V<T>, term: V<T>, inside: bool) -> V<T> {
    if inside {
        value + term
    } else {
        value
    }
}

#[inline(always)]
fn minus<T: Real>(value: V<T>, term: V<T>, inside: bool) -> V<T> {
    if inside {
        value - term
    } else {
        value
    }
}

/// A_k on a 3 × 3 window's blocks whose first node is `node`. A side outside the tile
/// takes its links out of every sum and leaves the other terms in their order, which is
/// [`flow`] on the window clipped to the tile.
#[inline(always)]
unsafe fn flowed<T: Real>(
    s: &Steps<T>,
    window: &[V<T>; 9],
    node: isize,
    sides: &Sides,
) -> [V<T>; 9] {
    let (top, bottom, left, right) = (sides.top, sides.bottom, sides.left, sides.right);
    let cols = s.cols;
    let (kh, kv) = (s.kh, s.kv);
    let (n1, n2) = (node + cols, node + 2 * cols);
    let (h00, h01) = (
        link(kh, node, top && left),
        link(kh, node + 1, top && right),
    );
    let (h10, h11) = (link(kh, n1, left), link(kh, n1 + 1, right));
    let (h20, h21) = (
        link(kh, n2, bottom && left),
        link(kh, n2 + 1, bottom && right),
    );
    let (v00, v01) = (link(kv, node, top && left), link(kv, node + 1, top));
    let v02 = link(kv, node + 2, top && right);
    let (v10, v11) = (link(kv, n1, bottom && left), link(kv, n1 + 1, bottom));
    let v12 = link(kv, n1 + 2, bottom && right);
    let [s00, s01, s02, s10, s11, s12, s20, s21, s22] = *window;
    let (f0, f1) = (h00 * (s00 - s01), h01 * (s01 - s02));
    let (f2, f3) = (h10 * (s10 - s11), h11 * (s11 - s12));
    let (f4, f5) = (h20 * (s20 - s21), h21 * (s21 - s22));
    let (g0, g1, g2) = (v00 * (s00 - s10), v01 * (s01 - s11), v02 * (s02 - s12));
    let (g3, g4, g5) = (v10 * (s10 - s20), v11 * (s11 - s21), v12 * (s12 - s22));
    [
        s00 - f0 - g0,
        minus(plus(s01, f0, left), f1, right) - g1,
        s02 + f1 - g2,
        minus(plus(s10 - f2, g0, top), g3, bottom),
        minus(
            plus(minus(plus(s11, f2, left), f3, right), g1, top),
            g4,
            bottom,
        ),
        minus(plus(s12 + f3, g2, top), g5, bottom),
        s20 - f4 + g3,
        minus(plus(s21, f4, left), f5, right) + g4,
        s22 + f5 + g5,
    ]
}

/// One block ← A_k block on an interior 3 × 3 window (flow radius 1), in registers; the
/// same sums in the same order as [`flow`].
#[inline(always)]
unsafe fn flow_3x3<T: Real>(s: &Steps<T>, state: *mut T, node: isize, step: isize, offset: isize) {
    let sides = Sides {
        top: true,
        bottom: true,
        left: true,
        right: true,
    };
    let centre = (node + s.cols + 1) * step + offset;
    let line = s.cols * step;
    let blocks = window(state, centre, line, step, &sides);
    let blocks = flowed(s, &blocks, node, &sides);
    put_window(state, centre, line, step, &blocks, &sides);
}

/// One block ← A_k block on the window [x0, x1] × [y0, y1] (global rows and columns).
/// Every flux is taken from the old state first (horizontal links, then vertical), then
/// applied link by link in the same order.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn flow<T: Real>(
    s: &Steps<T>,
    state: *mut T,
    flux: &mut [V<T>],
    x0: isize,
    x1: isize,
    y0: isize,
    y1: isize,
    step: isize,
    offset: isize,
) {
    let (cols, kh, kv) = (s.cols, s.kh, s.kv);
    let down = cols * step; // to the node one row down
    let mut m = 0;
    for y in y0..=y1 {
        let base = (y - s.row0) * cols - s.col0;
        for x in x0..x1 {
            let a = (base + x) * step + offset;
            flux[m] = *kh.offset(base + x) * (V::load(state, a) - V::load(state, a + step));
            m += 1;
        }
    }
    for y in y0..y1 {
        let base = (y - s.row0) * cols - s.col0;
        for x in x0..=x1 {
            let a = (base + x) * step + offset;
            flux[m] = *kv.offset(base + x) * (V::load(state, a) - V::load(state, a + down));
            m += 1;
        }
    }
    m = 0;
    for y in y0..=y1 {
        let base = (y - s.row0) * cols - s.col0;
        for x in x0..x1 {
            exchange(state, (base + x) * step + offset, step, flux[m]);
            m += 1;
        }
    }
    for y in y0..y1 {
        let base = (y - s.row0) * cols - s.col0;
        for x in x0..=x1 {
            exchange(state, (base + x) * step + offset, down, flux[m]);
            m += 1;
        }
    }
}

/// The flux leaves the node whose block is at `a` for the one `apart` further on.
#[inline(always)]
unsafe fn exchange<T: Real>(state: *mut T, a: isize, apart: isize, flux: V<T>) {
    (V::load(state, a) - flux).store(state, a);
    (V::load(state, a + apart) + flux).store(state, a + apart);
}

/// Height units per volume unit of each step's stencil, renormalised on the grid: near the
/// grid's edge a stencil is cut, and every droplet keeps all of its volume on the grid.
#[allow(clippy::too_many_arguments)]
pub unsafe fn droplet_weights(
    centre_x: *const i64,
    centre_y: *const i64,
    stencil_of: *const i64,
    stencils: *const f64,
    size: isize,
    factors: *const f64,
    nx: isize,
    ny: isize,
    scale: f64,
    out: *mut f64,
    steps: isize,
) {
    let half = size / 2;
    for k in 0..steps {
        let stencil = stencils.offset(*stencil_of.offset(k) as isize * size * size);
        let mut total = 0.0;
        for dy in 0..size {
            let y = *centre_y.offset(k) as isize + dy - half;
            if 0 <= y && y < ny {
                for dx in 0..size {
                    let x = *centre_x.offset(k) as isize + dx - half;
                    if 0 <= x && x < nx {
                        total += *stencil.offset(dy * size + dx);
                    }
                }
            }
        }
        *out.offset(k) = scale * *factors.offset(k) / total;
    }
}
