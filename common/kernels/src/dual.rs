//! Algorithm 1's vector work on a share's tile: lines 6, 8–10 in single passes.
//!
//! Two-dimensional arrays are (tile nodes, N) read by their strides, so a view into the
//! sweeps' lane storage needs no copy.

use crate::args::Array;

/// Line 10, λ ← λ + γ ∇g, and the new λ into `staged` (the adjoint's lanes).
pub unsafe fn ascend(prices: &Array, step: f64, gradient: &Array, staged: &Array) {
    let (rows, cols) = (prices.shape[0], prices.shape[1] as usize);
    let apart = prices.data != staged.data && prices.data != gradient.data;
    if apart && [prices, gradient, staged].iter().all(|a| a.strides[1] == 1) {
        // rows of unit stride (the usual case): slices, which the compiler vectorises
        for i in 0..rows {
            let p = std::slice::from_raw_parts_mut(prices.at2(i, 0), cols);
            let g = std::slice::from_raw_parts(gradient.at2(i, 0) as *const f64, cols);
            let s = std::slice::from_raw_parts_mut(staged.at2(i, 0), cols);
            for j in 0..cols {
                let price = p[j] + step * g[j];
                p[j] = price;
                s[j] = price;
            }
        }
        return;
    }
    for i in 0..rows {
        for j in 0..cols as isize {
            let price = *prices.at2(i, j) + step * *gradient.at2(i, j);
            *prices.at2(i, j) = price;
            *staged.at2(i, j) = price;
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
pub unsafe fn clipped_stationary_point(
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
        *previous.at2(i, 0) = 0.0;
        for j in 0..last {
            let error = (*prices.at2(i, j) - *moved.at2(i, j + 1)) * *e_factor.offset(j);
            *errors.at2(i, j) = error;
            *previous.at2(i, j + 1) = error;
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
pub unsafe fn gradient_and_sums(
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
                let g = (*errors.at2(row, j) - *predicted.at2(row, j)) - *z.at2(k, j);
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
