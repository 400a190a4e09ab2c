//! Drop levels: a continuous pattern on a printhead's few volumes by error diffusion.

/// `out[node]` = the level nearest `pattern[node]` plus the carried error, nodes in `path`
/// order; a tie goes to the lower level, and beyond the ends to the end level.
pub unsafe fn diffuse(
    pattern: *const f64,
    levels: &[f64],
    path: *const i64,
    count: isize,
    out: *mut f64,
) {
    let mut carry = 0.0;
    for i in 0..count {
        let node = *path.offset(i) as isize;
        let wanted = *pattern.offset(node) + carry;
        let k = levels.partition_point(|&level| level < wanted); // numpy's searchsorted, left
        let level = if k == 0 {
            levels[0]
        } else if k == levels.len() {
            levels[levels.len() - 1]
        } else if wanted - levels[k - 1] <= levels[k] - wanted {
            levels[k - 1]
        } else {
            levels[k]
        };
        *out.offset(node) = level;
        carry = wanted - level;
    }
}
