//! `inkjet._kernels`: the compiled kernels of inkjet-dmpc, built ahead of time at install.
//!
//! Each function takes numpy arrays and scalars positionally, checks them, and runs without
//! the GIL. The Python side (`inkjet/model/sweep.py`, `inkjet/mpc/*`,
//! `inkjet/model/levels.py`) builds the arrays; these functions only compute.

mod args;
mod dual;
mod lanes;
mod levels;
mod sweep;

use args::{without_gil, Args, Array, Dtype, Fail, NDARRAY};
use pyo3_ffi::*;
use std::ffi::c_char;
use std::ptr;
use std::sync::atomic::Ordering;

type Result<T> = std::result::Result<T, Fail>;

unsafe fn none() -> *mut PyObject {
    let none = Py_None();
    Py_IncRef(none);
    none
}

unsafe fn finish(result: Result<()>) -> *mut PyObject {
    match result {
        Ok(()) => none(),
        Err(()) => ptr::null_mut(),
    }
}

/// A kernel as Python calls it: `name` takes `count` positional arguments, which `body`
/// reads and checks through `a` (`?` on a failed check returns NULL with the Python error
/// `Args` set) before it computes; it returns None.
macro_rules! kernel {
    ($function:ident, $name:literal, $count:literal, |$a:ident| $body:block) => {
        unsafe extern "C" fn $function(
            _: *mut PyObject,
            items: *mut *mut PyObject,
            count: Py_ssize_t,
        ) -> *mut PyObject {
            finish((|| {
                let $a = Args::new($name, items, count, $count)?;
                $body
                Ok(())
            })())
        }
    };
}

/// Runs `$call` with `$S` the element type of lane storage `$storage`: float32 or float64.
macro_rules! on_storage {
    ($storage:expr, $S:ident => $call:expr) => {
        if $storage.float32 {
            type $S = f32;
            $call
        } else {
            type $S = f64;
            $call
        }
    };
}

const F64: Dtype = Dtype::F64;
const I64: Dtype = Dtype::I64;

// sweep(storage, out, volumes, backward, general, row0, rows, col0, cols, radius, nozzle_x,
// nozzle_y, commanded, centre_x, centre_y, stencil_of, stencils, weights, kh, kv, kind,
// corner): storage and the coefficients (stencils, weights, kh, kv) of one float dtype,
// out and volumes float64
kernel!(py_sweep, "sweep", 22, |a| {
    let storage = a.array(0, "storage", 2, Dtype::Real, true, true)?;
    let backward = a.flag(3, "backward")?;
    let general = a.flag(4, "general")?;
    let rhs = if backward {
        a.array(1, "out", 2, F64, false, true)?
    } else {
        a.array(2, "volumes", 2, F64, false, false)?
    };
    let (row0, rows, col0, cols) = (
        a.int(5, "row0")?,
        a.int(6, "rows")?,
        a.int(7, "col0")?,
        a.int(8, "cols")?,
    );
    let radius = a.int(9, "radius")?;
    let int = |at: isize, name: &str| a.array(at, name, 1, I64, true, false);
    let (nozzle_x, nozzle_y, commanded) = (
        int(10, "nozzle_x")?,
        int(11, "nozzle_y")?,
        int(12, "commanded")?,
    );
    let (centre_x, centre_y, stencil_of) = (
        int(13, "centre_x")?,
        int(14, "centre_y")?,
        int(15, "stencil_of")?,
    );
    let real = Dtype::of_floats(storage.float32); // the coefficients' dtype is the storage's
    let stencils = a.array(16, "stencils", 3, real, true, false)?;
    let weights = a.array(17, "weights", 1, real, true, false)?;
    let kh = a.array(18, "kh", 1, real, true, false)?;
    let kv = a.array(19, "kv", 1, real, true, false)?;
    let kind = a.array(20, "kind", 1, Dtype::I8, true, false)?;
    let corner = int(21, "corner")?;
    let steps = nozzle_x.len();
    let nodes = rows * cols;
    a.require(
        storage.shape[1] % lanes::W as isize == 0,
        "storage rows must be whole blocks of 8 lanes",
    )?;
    a.require(
        storage.shape[0] == nodes && rhs.shape[1] <= storage.shape[1],
        "storage must hold the tile's nodes and lanes",
    )?;
    a.require(
        rhs.shape[1] == 0 || rhs.shape[0] == nodes,
        "out or volumes must have a row per tile node",
    )?;
    a.require(
        kh.len() == nodes && kv.len() == nodes,
        "kh and kv must have one link per tile node",
    )?;
    a.require(
        stencils.shape[1] == stencils.shape[2],
        "stencils must be square",
    )?;
    for (array, name) in [
        (&nozzle_y, "nozzle_y"),
        (&commanded, "commanded"),
        (&centre_x, "centre_x"),
        (&centre_y, "centre_y"),
        (&stencil_of, "stencil_of"),
        (&weights, "weights"),
        (&kind, "kind"),
        (&corner, "corner"),
    ] {
        a.require(
            array.len() == steps,
            &format!("{name} must have one entry per step"),
        )?;
    }
    let tile = [row0, rows, col0, cols, radius];
    let at = [
        &nozzle_x,
        &nozzle_y,
        &commanded,
        &centre_x,
        &centre_y,
        &stencil_of,
        &corner,
    ];
    let coefficients = [&stencils, &weights, &kh, &kv];
    on_storage!(storage, S => {
        let steps_of = steps_of::<S>(tile, at, coefficients, &kind);
        let lanes_of = lanes_of::<S>(&storage, &rhs);
        without_gil(|| sweep::sweep(&steps_of, &lanes_of, backward, general));
    });
});

/// A tile's steps as the sweep reads them: the tile (row0, rows, col0, cols, radius), the
/// steps' indices (nozzle x and y, commanded, centre x and y, stencil_of, corner), their
/// coefficients of element type T (stencils, weights, kh, kv) and kinds.
unsafe fn steps_of<T>(
    tile: [isize; 5],
    at: [&Array; 7],
    coefficients: [&Array; 4],
    kind: &Array,
) -> sweep::Steps<T> {
    let [row0, rows, col0, cols, radius] = tile;
    let [nozzle_x, nozzle_y, commanded, centre_x, centre_y, stencil_of, corner] = at;
    let [stencils, weights, kh, kv] = coefficients;
    sweep::Steps {
        row0,
        rows,
        col0,
        cols,
        radius,
        count: nozzle_x.len(),
        nozzle_x: nozzle_x.i64(),
        nozzle_y: nozzle_y.i64(),
        commanded: commanded.i64(),
        centre_x: centre_x.i64(),
        centre_y: centre_y.i64(),
        stencil_of: stencil_of.i64(),
        stencils: stencils.data as *const T,
        size: stencils.shape[1],
        weights: weights.data as *const T,
        kh: kh.data as *const T,
        kv: kv.data as *const T,
        kind: kind.data as *const i8,
        corner: corner.i64(),
    }
}

/// The lane storage of element type T a sweep runs in, and its float64 right-hand sides.
unsafe fn lanes_of<T>(storage: &Array, rhs: &Array) -> sweep::Lanes<T> {
    sweep::Lanes {
        state: storage.data as *mut T,
        step: storage.shape[1],
        rows: rhs.f64(),
        row_stride: rhs.strides[0],
        lane_stride: rhs.strides[1],
        lanes: rhs.shape[1],
    }
}

// droplet_weights(centre_x, centre_y, stencil_of, stencils, factors, nx, ny, scale, out)
kernel!(py_droplet_weights, "droplet_weights", 9, |a| {
    let centre_x = a.array(0, "centre_x", 1, I64, true, false)?;
    let centre_y = a.array(1, "centre_y", 1, I64, true, false)?;
    let stencil_of = a.array(2, "stencil_of", 1, I64, true, false)?;
    let stencils = a.array(3, "stencils", 3, F64, true, false)?;
    let factors = a.array(4, "factors", 1, F64, true, false)?;
    let (nx, ny, scale) = (a.int(5, "nx")?, a.int(6, "ny")?, a.float(7, "scale")?);
    let out = a.array(8, "out", 1, F64, true, true)?;
    let steps = centre_x.len();
    for array in [&centre_y, &stencil_of, &factors, &out] {
        a.require(
            array.len() == steps,
            "every array must have one entry per step",
        )?;
    }
    let size = stencils.shape[1];
    without_gil(|| {
        sweep::droplet_weights(
            centre_x.i64(),
            centre_y.i64(),
            stencil_of.i64(),
            stencils.f64(),
            size,
            factors.f64(),
            nx,
            ny,
            scale,
            out.f64(),
            steps,
        )
    });
});

// ascend(prices, step, gradient, staged)
kernel!(py_ascend, "ascend", 4, |a| {
    let prices = a.array(0, "prices", 2, F64, false, true)?;
    let step = a.float(1, "step")?;
    let gradient = a.array(2, "gradient", 2, F64, false, false)?;
    let staged = a.array(3, "staged", 2, Dtype::Real, false, true)?;
    a.require(
        gradient.shape[..2] == prices.shape[..2] && staged.shape[..2] == prices.shape[..2],
        "prices, gradient and staged must have one shape",
    )?;
    on_storage!(staged, S => without_gil(|| dual::ascend::<S>(&prices, step, &gradient, &staged)));
});

// clipped_stationary_point(prices, moved, e_factor, pushed, c_u, u_scale, lower, upper,
// errors, inputs, previous)
kernel!(
    py_clipped_stationary_point,
    "clipped_stationary_point",
    11,
    |a| {
        let prices = a.array(0, "prices", 2, F64, false, false)?;
        let moved = a.array(1, "moved", 2, Dtype::Real, false, false)?;
        let e_factor = a.array(2, "e_factor", 1, F64, true, false)?;
        let pushed = a.array(3, "pushed", 1, F64, true, true)?;
        let c_u = a.array(4, "c_u", 1, F64, true, false)?;
        let (u_scale, lower, upper) = (
            a.float(5, "u_scale")?,
            a.float(6, "lower")?,
            a.float(7, "upper")?,
        );
        let errors = a.array(8, "errors", 2, F64, false, true)?;
        let inputs = a.array(9, "inputs", 1, F64, true, true)?;
        let previous = a.array(
            10,
            "previous",
            2,
            Dtype::of_floats(moved.float32),
            false,
            true,
        )?;
        let shape = &errors.shape[..2];
        a.require(
            shape[1] >= 1
                && &prices.shape[..2] == shape
                && &moved.shape[..2] == shape
                && &previous.shape[..2] == shape,
            "prices, moved, errors and previous must have one shape",
        )?;
        a.require(
            e_factor.len() == shape[1],
            "e_factor must have one entry per horizon step",
        )?;
        a.require(
            pushed.len() == inputs.len() && c_u.len() == inputs.len(),
            "pushed, c_u and inputs must have one length",
        )?;
        on_storage!(moved, S => without_gil(|| {
            dual::clipped_stationary_point::<S>(
                &prices,
                &moved,
                e_factor.f64(),
                pushed.f64(),
                c_u.f64(),
                u_scale,
                lower,
                upper,
                &errors,
                inputs.f64(),
                inputs.len(),
                &previous,
            )
        }));
    }
);

// gradient_and_sums(errors, predicted, z, prices, rows, starts, previous, step, first,
// gradient, sums)
kernel!(py_gradient_and_sums, "gradient_and_sums", 11, |a| {
    let (errors, predicted, z, prices, rows, starts) = line_8(&a, 4)?;
    let previous = a.array(6, "previous", 2, F64, false, false)?;
    let step = a.float(7, "step")?;
    let first = a.flag(8, "first")?;
    let gradient = a.array(9, "gradient", 2, F64, false, true)?;
    let (sums, regions) = sums_of(&a, 10, 4, &starts)?;
    let shape = &gradient.shape[..2];
    a.require(
        &errors.shape[..2] == shape
            && &predicted.shape[..2] == shape
            && &prices.shape[..2] == shape
            && &previous.shape[..2] == shape,
        "errors, predicted, prices, previous and gradient must have one shape",
    )?;
    a.require(
        z.shape[0] == rows.len() && z.shape[1] == shape[1],
        "z must have a row per own row",
    )?;
    regions_in(&a, &rows, &starts, shape[0])?;
    on_storage!(predicted, S => without_gil(|| {
        dual::gradient_and_sums::<S>(
            &errors,
            &predicted,
            &z,
            &prices,
            rows.i64(),
            starts.i64(),
            regions,
            &previous,
            step,
            first,
            &gradient,
            &sums,
        )
    }));
});

/// What every line-8 kernel reads first: errors, predicted (the forward sweep's lane
/// storage, float32 or float64), z and prices (arguments 0–3), and the own rows and each
/// region's start among them (at `rows_at` and after it).
unsafe fn line_8(a: &Args, rows_at: isize) -> Result<(Array, Array, Array, Array, Array, Array)> {
    let tile = |at: isize, name: &str| a.array(at, name, 2, F64, false, false);
    Ok((
        tile(0, "errors")?,
        a.array(1, "predicted", 2, Dtype::Real, false, false)?,
        tile(2, "z")?,
        tile(3, "prices")?,
        a.array(rows_at, "rows", 1, I64, true, false)?,
        a.array(rows_at + 1, "starts", 1, I64, true, false)?,
    ))
}

/// The partial sums (argument `at`, written): a row of `columns` per region of `starts`;
/// and how many regions there are.
unsafe fn sums_of(a: &Args, at: isize, columns: isize, starts: &Array) -> Result<(Array, isize)> {
    let sums = a.array(at, "sums", 2, F64, true, true)?;
    let regions = starts.len() - 1;
    a.require(
        regions >= 0 && sums.shape[0] == regions && sums.shape[1] == columns,
        &format!("sums must be (regions, {columns})"),
    )?;
    Ok((sums, regions))
}

/// Checks that `rows` index rows below `bound` and `starts` rise within them.
unsafe fn regions_in(
    a: &Args,
    rows: &args::Array,
    starts: &args::Array,
    bound: isize,
) -> Result<()> {
    let (starts_at, rows_at) = (starts.i64(), rows.i64());
    let mut last = 0;
    for region in 0..starts.len() {
        let start = *starts_at.offset(region);
        a.require(
            start >= last && start <= rows.len() as i64,
            "starts must rise within the rows",
        )?;
        last = start;
    }
    for k in 0..rows.len() {
        let row = *rows_at.offset(k);
        a.require(
            0 <= row && (row as isize) < bound,
            "rows must be rows of the tile",
        )?;
    }
    Ok(())
}

// scaled_gradient_and_sums(errors, predicted, z, prices, inputs, c_u, rows, starts, node,
// curvature, weights, r, rho, lower, upper, base_gradient, base_direction, base_step,
// first, gradient, direction, sums)
kernel!(
    py_scaled_gradient_and_sums,
    "scaled_gradient_and_sums",
    22,
    |a| {
        let tile = |at: isize, name: &str, writes: bool| a.array(at, name, 2, F64, false, writes);
        let (errors, predicted, z, prices, rows, starts) = line_8(&a, 6)?;
        let (inputs, c_u) = (tile(4, "inputs", false)?, tile(5, "c_u", false)?);
        let node = a.flag(8, "node")?;
        let curvature = a.array(9, "curvature", 1, F64, true, false)?;
        let weights = a.array(10, "weights", 1, F64, true, false)?;
        let (r, rho) = (a.float(11, "r")?, a.float(12, "rho")?);
        let (lower, upper) = (a.float(13, "lower")?, a.float(14, "upper")?);
        let base_gradient = tile(15, "base_gradient", false)?;
        let base_direction = tile(16, "base_direction", false)?;
        let base_step = a.float(17, "base_step")?;
        let first = a.flag(18, "first")?;
        let gradient = tile(19, "gradient", true)?;
        let direction = tile(20, "direction", true)?;
        let (sums, regions) = sums_of(&a, 21, 7, &starts)?;
        let shape = &direction.shape[..2];
        a.require(
        [&errors, &predicted, &prices, &inputs, &c_u, &base_direction]
            .iter()
            .all(|t| &t.shape[..2] == shape),
        "errors, predicted, prices, inputs, c_u, base_direction and direction must have one shape",
    )?;
        a.require(
            [&z, &base_gradient, &gradient]
                .iter()
                .all(|t| t.shape[0] == rows.len() && t.shape[1] == shape[1]),
            "z, base_gradient and gradient must have a row per own row",
        )?;
        a.require(
            shape[1] >= 1 && shape[1] as usize <= dual::MAX_LANES && weights.len() == shape[1],
            "weights must have one entry per horizon step, at most 64",
        )?;
        a.require(
            [
                &errors,
                &predicted,
                &z,
                &prices,
                &inputs,
                &c_u,
                &base_gradient,
                &base_direction,
                &gradient,
                &direction,
            ]
            .iter()
            .all(|t| t.strides[1] == 1 || t.shape[1] == 1),
            "every array's lanes must have unit stride",
        )?;
        a.require(
            !node || curvature.len() == rows.len(),
            "curvature must have one entry per own row",
        )?;
        a.require(r > 0.0 && rho >= 0.0, "r must be > 0 and rho ≥ 0")?;
        regions_in(&a, &rows, &starts, shape[0])?;
        let weights =
            std::slice::from_raw_parts(weights.f64() as *const f64, weights.len() as usize);
        let curvature = if node {
            Some(curvature.f64() as *const f64)
        } else {
            None
        };
        let metric = dual::Metric::new(curvature, weights, r, rho, lower, upper);
        on_storage!(predicted, S => without_gil(|| {
            dual::scaled_gradient_and_sums::<S>(
                &errors,
                &predicted,
                &z,
                &prices,
                &inputs,
                &c_u,
                rows.i64(),
                starts.i64(),
                regions,
                &metric,
                weights,
                r,
                &base_gradient,
                &base_direction,
                base_step,
                first,
                &gradient,
                &direction,
                &sums,
            )
        }));
    }
);

// nesterov_gradient_and_sums(errors, predicted, z, prices, iterate, scale, rows, starts,
// direction, sums)
kernel!(
    py_nesterov_gradient_and_sums,
    "nesterov_gradient_and_sums",
    10,
    |a| {
        let tile = |at: isize, name: &str, writes: bool| a.array(at, name, 2, F64, false, writes);
        let (errors, predicted, z, prices, rows, starts) = line_8(&a, 6)?;
        let (iterate, scale) = (tile(4, "iterate", false)?, tile(5, "scale", false)?);
        let direction = tile(8, "direction", true)?;
        let (sums, regions) = sums_of(&a, 9, 4, &starts)?;
        let shape = &direction.shape[..2];
        a.require(
            [&errors, &predicted, &prices, &iterate]
                .iter()
                .all(|t| &t.shape[..2] == shape),
            "errors, predicted, prices, iterate and direction must have one shape",
        )?;
        a.require(
            [&z, &scale]
                .iter()
                .all(|t| t.shape[0] == rows.len() && t.shape[1] == shape[1]),
            "z and scale must have a row per own row",
        )?;
        regions_in(&a, &rows, &starts, shape[0])?;
        on_storage!(predicted, S => without_gil(|| {
            dual::nesterov_gradient_and_sums::<S>(
                &errors,
                &predicted,
                &z,
                &prices,
                &iterate,
                &scale,
                rows.i64(),
                starts.i64(),
                regions,
                &direction,
                &sums,
            )
        }));
    }
);

// extrapolate(prices, iterate, direction, step, momentum, staged)
kernel!(py_extrapolate, "extrapolate", 6, |a| {
    let prices = a.array(0, "prices", 2, F64, false, true)?;
    let iterate = a.array(1, "iterate", 2, F64, false, true)?;
    let direction = a.array(2, "direction", 2, F64, false, false)?;
    let (step, momentum) = (a.float(3, "step")?, a.float(4, "momentum")?);
    let staged = a.array(5, "staged", 2, Dtype::Real, false, true)?;
    let shape = &prices.shape[..2];
    a.require(
        [&iterate, &direction, &staged]
            .iter()
            .all(|t| &t.shape[..2] == shape),
        "prices, iterate, direction and staged must have one shape",
    )?;
    on_storage!(staged, S => without_gil(|| {
        dual::extrapolate::<S>(&prices, &iterate, &direction, step, momentum, &staged)
    }));
});

// column_sums(rows, total)
kernel!(py_column_sums, "column_sums", 2, |a| {
    let rows = a.array(0, "rows", 2, F64, false, false)?;
    let total = a.array(1, "total", 1, F64, true, true)?;
    a.require(
        total.len() == rows.shape[1],
        "total must have one entry per column",
    )?;
    without_gil(|| dual::column_sums(&rows, total.f64()));
});

unsafe fn rows_in(a: &Args, indices: &args::Array, bound: isize, name: &str) -> Result<()> {
    for i in 0..indices.len() {
        let row = *indices.i64().offset(i);
        a.require(
            0 <= row && (row as isize) < bound,
            &format!("{name} must index rows of their array"),
        )?;
    }
    Ok(())
}

// put_rows(source, picks, target, positions)
kernel!(py_put_rows, "put_rows", 4, |a| {
    let source = a.array(0, "source", 2, F64, false, false)?;
    let picks = a.array(1, "picks", 1, I64, true, false)?;
    let target = a.array(2, "target", 2, F64, false, true)?;
    let positions = a.array(3, "positions", 1, I64, true, false)?;
    a.require(
        picks.len() == positions.len() && source.shape[1] >= target.shape[1],
        "picks and positions must pair up",
    )?;
    rows_in(&a, &picks, source.shape[0], "picks")?;
    rows_in(&a, &positions, target.shape[0], "positions")?;
    without_gil(|| dual::put_rows(&source, picks.i64(), &target, positions.i64(), picks.len()));
});

// take_rows(source, rows, out)
kernel!(py_take_rows, "take_rows", 3, |a| {
    let source = a.array(0, "source", 2, F64, false, false)?;
    let rows = a.array(1, "rows", 1, I64, true, false)?;
    let out = a.array(2, "out", 2, F64, false, true)?;
    a.require(
        out.shape[0] == rows.len() && out.shape[1] <= source.shape[1],
        "out must have a row per index",
    )?;
    rows_in(&a, &rows, source.shape[0], "rows")?;
    without_gil(|| dual::take_rows(&source, rows.i64(), &out));
});

// diffuse(pattern, levels, path, out)
kernel!(py_diffuse, "diffuse", 4, |a| {
    let pattern = a.array(0, "pattern", 1, F64, true, false)?;
    let levels = a.array(1, "levels", 1, F64, true, false)?;
    let path = a.array(2, "path", 1, I64, true, false)?;
    let out = a.array(3, "out", 1, F64, true, true)?;
    a.require(levels.len() >= 1, "levels must not be empty")?;
    a.require(out.len() == pattern.len(), "out must be as long as pattern")?;
    rows_in(&a, &path, pattern.len(), "path")?;
    let levels = std::slice::from_raw_parts(levels.f64(), levels.len() as usize);
    without_gil(|| levels::diffuse(pattern.f64(), levels, path.i64(), path.len(), out.f64()));
});

macro_rules! method {
    ($name:literal, $function:ident, $doc:literal) => {
        PyMethodDef {
            ml_name: concat!($name, "\0").as_ptr() as *const c_char,
            ml_meth: PyMethodDefPointer {
                PyCFunctionFast: $function,
            },
            ml_flags: METH_FASTCALL,
            ml_doc: concat!($doc, "\0").as_ptr() as *const c_char,
        }
    };
}

static mut METHODS: [PyMethodDef; 13] = [
    method!("sweep", py_sweep, "Forward: storage <- A storage + B volumes. Backward: out += B^T storage, storage <- A^T storage."),
    method!("droplet_weights", py_droplet_weights, "Each step's stencil weight, renormalised on the grid, into out."),
    method!("ascend", py_ascend, "prices += step * gradient, the new prices also into staged."),
    method!("clipped_stationary_point", py_clipped_stationary_point, "Algorithm 1 line 6 in closed form."),
    method!("gradient_and_sums", py_gradient_and_sums, "Algorithm 1 line 8 on the own rows and each region's partial sums."),
    method!("scaled_gradient_and_sums", py_scaled_gradient_and_sums, "Line 8 on the own rows, the scaled step's direction and each region's partial sums."),
    method!("nesterov_gradient_and_sums", py_nesterov_gradient_and_sums, "Line 8 on the own rows, Nesterov's direction and each region's partial sums."),
    method!("extrapolate", py_extrapolate, "Nesterov's update: prices and iterate moved, the new prices also into staged."),
    method!("column_sums", py_column_sums, "Column sums of rows, added row after row, into total."),
    method!("put_rows", py_put_rows, "target[positions] = source[picks], row by row."),
    method!("take_rows", py_take_rows, "out = source[rows], row by row."),
    method!("diffuse", py_diffuse, "pattern on the drop levels by error diffusion along path, into out."),
    PyMethodDef::zeroed(),
];

static mut MODULE: PyModuleDef = PyModuleDef {
    m_base: PyModuleDef_HEAD_INIT,
    m_name: c"inkjet._kernels".as_ptr(),
    m_doc: c"The compiled kernels of inkjet-dmpc.".as_ptr(),
    m_size: 0,
    m_methods: ptr::null_mut(),
    m_slots: ptr::null_mut(),
    m_traverse: None,
    m_clear: None,
    m_free: None,
};

#[allow(non_snake_case)]
#[no_mangle]
pub unsafe extern "C" fn PyInit__kernels() -> *mut PyObject {
    let numpy = PyImport_ImportModule(c"numpy".as_ptr());
    if numpy.is_null() {
        return ptr::null_mut();
    }
    let ndarray = PyObject_GetAttrString(numpy, c"ndarray".as_ptr());
    Py_DecRef(numpy);
    if ndarray.is_null() {
        return ptr::null_mut();
    }
    NDARRAY.store(ndarray as *mut PyTypeObject, Ordering::Relaxed); // kept for the process
    MODULE.m_methods = ptr::addr_of_mut!(METHODS) as *mut PyMethodDef;
    let module = PyModule_Create(ptr::addr_of_mut!(MODULE));
    if module.is_null() {
        return module;
    }
    let lanes = PyLong_FromSsize_t(lanes::W as isize);
    if PyModule_AddObject(module, c"LANE_WIDTH".as_ptr(), lanes) < 0 {
        Py_DecRef(lanes);
        Py_DecRef(module);
        return ptr::null_mut();
    }
    module
}
