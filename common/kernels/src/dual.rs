//! Algorithm 1's vector work on a share's tile: lines 6, 8–10 in single passes, for the
//! paper's step and the scaled and Nesterov steps (`inkjet.mpc.price_step`).
//!
//! Two-dimensional arrays are (tile nodes, N) read by their strides, so a view into the
//! sweeps' lane storage needs no copy. The lane storage's elements are `S` (float64, or
//! float32 for float32 sweeps: `inkjet.model.sweep`); the arithmetic is float64 throughout,
//! each storage element widened as it is read and rounded as it is written.

use crate::args::Array;
use crate::lanes::Real;

/// Line 10, λ ← λ + γ ∇g, and the new λ into `staged` (the adjoint's lanes).
pub unsafe fn ascend<S: Real>(prices: &Array, step: f64, gradient: &Array, staged: &Array) {
    let (rows, cols) = (prices.shape[0], prices.shape[1] as usize);
    let apart = prices.data != staged.data && prices.data != gradient.data;
    if apart && [prices, gradient, staged].iter().all(|a| a.strides[1] == 1) {
        // rows of unit stride (the usual case): slices, which the compiler vectorises
        for i in 0..rows {
            let p = std::slice::from_raw_parts_mut(prices.at2(i, 0), cols);
            let g = std::slice::from_raw_parts(gradient.at2(i, 0) as *const f64, cols);
            let s = std::slice::from_raw_parts_mut(staged.at2_of::<S>(i, 0), cols);
            for j in 0..cols {
                let price = p[j] + step * g[j];
                p[j] = price;
                s[j] = S::of(price);
            }
        }
        return;
    }
    for i in 0..rows {
        for j in 0..cols as isize {
            let price = *prices.at2(i, j) + step * *gradient.at2(i, j);
            *prices.at2(i, j) = price;
            *staged.at2_of::<S>(i, j) = S::of(price);
        }
    }
}

/// Python's `min(max(x, lower), upper)`: a bound replaces x only when it is strictly past.
#[inline(always)]
fn clip(x: f64, lower: f64, upper: f64) -> f64 {
    let x = if lower > x { lower } else { x };
    if upper < x {
        upper
    } else {
        x
    }
}

/// Line 6 in closed form, and the lanes the gradient's forward sweep starts from.
///
/// u_i = clip((c_u − ℬᵀλ)_i / (−2 R), box) on the flat arrays, e_i = (λ_i − (𝒜ᵀλ)_{i+1})
/// · `e_factor`_i with e_factor = 1 / (−2 W_i), and previous_i = e_{i−1}, previous_0 = 0.
/// `pushed` is zeroed as it is read, ready for the next adjoint sweep to add ℬᵀλ into.
#[allow(clippy::too_many_arguments)]
pub unsafe fn clipped_stationary_point<S: Real>(
    prices: &Array,
    moved: &Array,
    e_factor: *const f64,
    pushed: *mut f64,
    c_u: *const f64,
    u_scale: f64,
    lower: f64,
    upper: f64,
    errors: &Array,
    inputs: *mut f64,
    count: isize,
    previous: &Array,
) {
    for k in 0..count {
        *inputs.offset(k) = clip((*c_u.offset(k) - *pushed.offset(k)) / u_scale, lower, upper);
        *pushed.offset(k) = 0.0;
    }
    let last = errors.shape[1] - 1;
    for i in 0..errors.shape[0] {
        *previous.at2_of::<S>(i, 0) = S::ZERO;
        for j in 0..last {
            let moved_next = (*moved.at2_of::<S>(i, j + 1)).wide();
            let error = (*prices.at2(i, j) - moved_next) * *e_factor.offset(j);
            *errors.at2(i, j) = error;
            *previous.at2_of::<S>(i, j + 1) = S::of(error);
        }
        *errors.at2(i, last) = *prices.at2(i, last) * *e_factor.offset(last);
    }
}

/// Line 8 on the own rows, and the partial sums of line 9, in one pass.
///
/// ∇g = (e − predicted) − z into `gradient`'s tile `rows` (the own nodes region by region:
/// `starts` cut them into regions; `z` is in the same order), and per region (Δgᵀ Δλ,
/// ‖Δg‖², ‖g‖², ‖λ‖²) into `sums`, with Δg = ∇g − `previous` and Δλ = `step` · `previous`.
/// `first`: no previous values, Δ = 0.
#[allow(clippy::too_many_arguments)]
pub unsafe fn gradient_and_sums<S: Real>(
    errors: &Array,
    predicted: &Array,
    z: &Array,
    prices: &Array,
    rows: *const i64,
    starts: *const i64,
    regions: isize,
    previous: &Array,
    step: f64,
    first: bool,
    gradient: &Array,
    sums: &Array,
) {
    for region in 0..regions {
        let (mut dg_dlam, mut dg_dg, mut grad_sq, mut price_sq) = (0.0, 0.0, 0.0, 0.0);
        for k in *starts.offset(region) as isize..*starts.offset(region + 1) as isize {
            let row = *rows.offset(k) as isize;
            for j in 0..gradient.shape[1] {
                let forecast = (*predicted.at2_of::<S>(row, j)).wide();
                let g = (*errors.at2(row, j) - forecast) - *z.at2(k, j);
                let lam = *prices.at2(row, j);
                let before = if first { g } else { *previous.at2(row, j) };
                *gradient.at2(row, j) = g;
                let dg = g - before;
                let dlam = if first { 0.0 } else { step * before };
                dg_dlam += dg * dlam;
                dg_dg += dg * dg;
                grad_sq += g * g;
                price_sq += lam * lam;
            }
        }
        *sums.at2(region, 0) = dg_dlam;
        *sums.at2(region, 1) = dg_dg;
        *sums.at2(region, 2) = grad_sq;
        *sums.at2(region, 3) = price_sq;
    }
}

/// The most horizon steps a node's lane block takes (the job allows N ≤ 50).
pub const MAX_LANES: usize = 64;

/// The scaled steps' metric: a node's lane block, or the identity (the unscaled BB step).
pub struct Metric {
    /// None: the identity. Some: (ℬℬᵀ1)_k per own row, the node's curvature from its inputs.
    curvature: Option<*const f64>,
    /// ½ ρ / R: the free inputs' term of a diagonal entry is this times (ℬℬᵀ1)_k.
    free: f64,
    lower: f64,
    upper: f64,
    /// The lane block's diagonal without the inputs' term, ½ (1/W_j + ρ²/W_{j−1}), and the
    /// entry between lanes j − 1 and j, −½ ρ / W_{j−1}: the same for every node.
    diagonal: [f64; MAX_LANES],
    off: [f64; MAX_LANES],
}

impl Metric {
    /// The lane blocks for error weights W_j (Q, …, Q, P), input weight R and ρ; `curvature`
    /// None for the identity.
    pub fn new(
        curvature: Option<*const f64>,
        weights: &[f64],
        r: f64,
        rho: f64,
        lower: f64,
        upper: f64,
    ) -> Metric {
        let (mut diagonal, mut off) = ([0.0f64; MAX_LANES], [0.0f64; MAX_LANES]);
        for (j, w) in weights.iter().enumerate() {
            diagonal[j] = 0.5 / w;
            if j > 0 {
                diagonal[j] += 0.5 * rho * rho / weights[j - 1];
                off[j] = -0.5 * rho / weights[j - 1];
            }
        }
        Metric {
            curvature,
            free: 0.5 * rho / r,
            lower,
            upper,
            diagonal,
            off,
        }
    }
}

/// Nodes whose lane blocks are solved side by side (one AVX2 register of float64 each).
const GROUP: usize = 4;

/// Lane j of up to [`GROUP`] nodes: `[lane][node]`, so a lane's arithmetic is one vector.
type Group = [[f64; GROUP]; MAX_LANES];

/// Solves the lane blocks P_k x = b of a group of nodes for two right-hand sides in place.
///
/// P_k = ½ (T W⁻¹ Tᵀ + (ρ b_k / R) M_k), T lower bidiagonal with 1 and −ρ, M_k the lanes
/// whose input is strictly inside the box: the dual Hessian's block of node k for a mode
/// that 𝒜 and ℬℬᵀ pass by the factor ρ. Tridiagonal, symmetric, positive definite: Thomas'
/// elimination, each pivot inverted once. `free` holds each node's and lane's inputs' term
/// (½ ρ b_k / R or 0). The nodes' chains are independent, so they run side by side.
#[inline(always)]
fn solve_node_blocks(
    metric: &Metric,
    lanes: usize,
    free: &Group,
    first: &mut Group,
    second: &mut Group,
) {
    let off = &metric.off;
    let mut inverse = [[0.0f64; GROUP]; MAX_LANES]; // 1 / pivot
    for j in 0..lanes {
        for n in 0..GROUP {
            let mut pivot = metric.diagonal[j] + free[j][n];
            if j > 0 {
                let l = off[j] * inverse[j - 1][n];
                pivot -= l * off[j];
                first[j][n] -= l * first[j - 1][n];
                second[j][n] -= l * second[j - 1][n];
            }
            inverse[j][n] = 1.0 / pivot;
        }
    }
    for n in 0..GROUP {
        first[lanes - 1][n] *= inverse[lanes - 1][n];
        second[lanes - 1][n] *= inverse[lanes - 1][n];
    }
    for j in (0..lanes - 1).rev() {
        for n in 0..GROUP {
            first[j][n] = (first[j][n] - off[j + 1] * first[j + 1][n]) * inverse[j][n];
            second[j][n] = (second[j][n] - off[j + 1] * second[j + 1][n]) * inverse[j][n];
        }
    }
}

/// Row `i` of a 2-D array of `T` whose lanes have unit stride, as a slice of `lanes`.
#[inline(always)]
unsafe fn row<'a, T>(array: &Array, i: isize, lanes: usize) -> &'a [T] {
    std::slice::from_raw_parts(array.at2_of::<T>(i, 0) as *const T, lanes)
}

/// The same, to write.
#[inline(always)]
unsafe fn row_mut<'a>(array: &Array, i: isize, lanes: usize) -> &'a mut [f64] {
    std::slice::from_raw_parts_mut(array.at2(i, 0), lanes)
}

/// Line 8 on the own rows, the scaled step's direction and its partial sums, a group of
/// nodes at a time (their lane blocks solved side by side).
///
/// ∇g = (e − predicted) − z into `gradient` (own rows in region order, as `z`) and
/// d = P_k⁻¹ ∇g into `direction`'s tile `rows` (`metric`: P_k node k's lane block, or the
/// identity). Per region into `sums`: (Δgᵀ Δλ, Δgᵀ P⁻¹ Δg, ‖d‖², ‖λ‖², ∇gᵀ d, g_j(λ),
/// ‖∇g‖²), with Δg = ∇g − `base_gradient`, Δλ = `base_step` · `base_direction` and g_j(λ)
/// the region's terms of the dual function, W e² + R u² + c_u u + λ ∇g (its constant left
/// out). `first`: no base yet, Δ = 0. Every array's lanes have unit stride.
#[allow(clippy::too_many_arguments)]
pub unsafe fn scaled_gradient_and_sums<S: Real>(
    errors: &Array,
    predicted: &Array,
    z: &Array,
    prices: &Array,
    inputs: &Array,
    c_u: &Array,
    rows: *const i64,
    starts: *const i64,
    regions: isize,
    metric: &Metric,
    weights: &[f64],
    r: f64,
    base_gradient: &Array,
    base_direction: &Array,
    base_step: f64,
    first: bool,
    gradient: &Array,
    direction: &Array,
    sums: &Array,
) {
    let lanes = gradient.shape[1] as usize;
    let step = if first { 0.0 } else { base_step };
    let (mut d, mut h, mut free): (Group, Group, Group) = (
        [[0.0; GROUP]; MAX_LANES],
        [[0.0; GROUP]; MAX_LANES],
        [[0.0; GROUP]; MAX_LANES],
    );
    for region in 0..regions {
        let mut total = [0.0f64; 7];
        let (begin, end) = (
            *starts.offset(region) as isize,
            *starts.offset(region + 1) as isize,
        );
        let mut k = begin;
        while k < end {
            // a group of the region's nodes: ∇g and Δg, then their directions side by side
            let count = (end - k).min(GROUP as isize) as usize;
            for lane in 0..lanes {
                for n in count..GROUP {
                    (d[lane][n], h[lane][n], free[lane][n]) = (0.0, 0.0, 0.0); // padding
                }
            }
            for n in 0..count {
                let (at, kn) = (*rows.offset(k + n as isize) as isize, k + n as isize);
                let (e, p, zk): (&[f64], &[S], &[f64]) = (
                    row(errors, at, lanes),
                    row(predicted, at, lanes),
                    row(z, kn, lanes),
                );
                let (u, g): (&[f64], _) = (row(inputs, at, lanes), row_mut(gradient, kn, lanes));
                let base: &[f64] = row(base_gradient, kn, lanes);
                let curvature = metric
                    .curvature
                    .map_or(0.0, |c| metric.free * *c.offset(kn));
                for j in 0..lanes {
                    g[j] = (e[j] - p[j].wide()) - zk[j];
                    d[j][n] = g[j];
                    h[j][n] = if first { 0.0 } else { g[j] - base[j] };
                    let inside = metric.lower < u[j] && u[j] < metric.upper;
                    free[j][n] = if inside { curvature } else { 0.0 };
                }
            }
            if metric.curvature.is_some() {
                solve_node_blocks(metric, lanes, &free, &mut d, &mut h);
            }
            for n in 0..count {
                let (at, kn) = (*rows.offset(k + n as isize) as isize, k + n as isize);
                let (e, lam, u, c): (&[f64], &[f64], &[f64], &[f64]) = (
                    row(errors, at, lanes),
                    row(prices, at, lanes),
                    row(inputs, at, lanes),
                    row(c_u, at, lanes),
                );
                let (g, base): (&[f64], &[f64]) =
                    (row(gradient, kn, lanes), row(base_gradient, kn, lanes));
                let (out, moved): (_, &[f64]) = (
                    row_mut(direction, at, lanes),
                    row(base_direction, at, lanes),
                );
                for j in 0..lanes {
                    let dg = if first { 0.0 } else { g[j] - base[j] };
                    out[j] = d[j][n];
                    total[0] += dg * (step * moved[j]);
                    total[1] += dg * h[j][n];
                    total[2] += d[j][n] * d[j][n];
                    total[3] += lam[j] * lam[j];
                    total[4] += g[j] * d[j][n];
                    total[5] +=
                        weights[j] * e[j] * e[j] + r * u[j] * u[j] + c[j] * u[j] + lam[j] * g[j];
                    total[6] += g[j] * g[j];
                }
            }
            k += count as isize;
        }
        for (column, value) in total.iter().enumerate() {
            *sums.at2(region, column as isize) = *value;
        }
    }
}

/// Line 8 on the own rows with Nesterov's direction and partial sums, in one pass.
///
/// ∇g at the extrapolated prices y = `prices`, d = `scale` · ∇g (scale = D⁻¹ per own row in
/// region order) into `direction`'s tile `rows`, and per region (‖v‖², ∇gᵀ v, ‖λ‖², ‖∇g‖²)
/// into `sums`, with v = y + d − λ = λ^{s+1} − λ^s and λ = `iterate`.
#[allow(clippy::too_many_arguments)]
pub unsafe fn nesterov_gradient_and_sums<S: Real>(
    errors: &Array,
    predicted: &Array,
    z: &Array,
    prices: &Array,
    iterate: &Array,
    scale: &Array,
    rows: *const i64,
    starts: *const i64,
    regions: isize,
    direction: &Array,
    sums: &Array,
) {
    for region in 0..regions {
        let mut total = [0.0f64; 4];
        for k in *starts.offset(region) as isize..*starts.offset(region + 1) as isize {
            let row = *rows.offset(k) as isize;
            for j in 0..direction.shape[1] {
                let forecast = (*predicted.at2_of::<S>(row, j)).wide();
                let g = (*errors.at2(row, j) - forecast) - *z.at2(k, j);
                let d = *scale.at2(k, j) * g;
                let lam = *iterate.at2(row, j);
                let change = (*prices.at2(row, j) + d) - lam;
                *direction.at2(row, j) = d;
                total[0] += change * change;
                total[1] += g * change;
                total[2] += lam * lam;
                total[3] += g * g;
            }
        }
        for (column, value) in total.iter().enumerate() {
            *sums.at2(region, column as isize) = *value;
        }
    }
}

/// Nesterov's update on the tile: λ⁺ = y + γ d, y ← λ⁺ + β (λ⁺ − λ), λ ← λ⁺, and the new y
/// into `staged` (the adjoint's lanes), as `ascend` does.
pub unsafe fn extrapolate<S: Real>(
    prices: &Array,
    iterate: &Array,
    direction: &Array,
    step: f64,
    momentum: f64,
    staged: &Array,
) {
    for i in 0..prices.shape[0] {
        for j in 0..prices.shape[1] {
            let next = *prices.at2(i, j) + step * *direction.at2(i, j);
            let price = next + momentum * (next - *iterate.at2(i, j));
            *iterate.at2(i, j) = next;
            *prices.at2(i, j) = price;
            *staged.at2_of::<S>(i, j) = S::of(price);
        }
    }
}

/// Column sums of `rows` into `total`, added row after row (a tray has thousands of regions).
pub unsafe fn column_sums(rows: &Array, total: *mut f64) {
    for column in 0..rows.shape[1] {
        *total.offset(column) = 0.0;
    }
    for row in 0..rows.shape[0] {
        for column in 0..rows.shape[1] {
            *total.offset(column) += *rows.at2(row, column);
        }
    }
}

/// `target[positions[i]] = source[picks[i]]`, row by row.
pub unsafe fn put_rows(
    source: &Array,
    picks: *const i64,
    target: &Array,
    positions: *const i64,
    count: isize,
) {
    for i in 0..count {
        let (from, to) = (*picks.offset(i) as isize, *positions.offset(i) as isize);
        for j in 0..target.shape[1] {
            *target.at2(to, j) = *source.at2(from, j);
        }
    }
}

/// `out[i] = source[rows[i]]`, row by row.
pub unsafe fn take_rows(source: &Array, rows: *const i64, out: &Array) {
    for i in 0..out.shape[0] {
        let from = *rows.offset(i) as isize;
        for j in 0..out.shape[1] {
            *out.at2(i, j) = *source.at2(from, j);
        }
    }
}
