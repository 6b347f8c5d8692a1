//! Position-embedding interpolation with PyTorch's bicubic semantics, as DINOv2's original code calls it:
//! `F.interpolate(table, scale_factor=((g + 0.1) / M, (g + 0.1) / M), mode="bicubic")`, align_corners
//! false, no antialias. With a scale factor given, PyTorch maps output pixel `o` to the input coordinate
//! `(o + 0.5) / scale - 0.5` using that scale (not g / M), takes the cubic convolution kernel with
//! A = -0.75 over the 4 x 4 neighbours and clamps indices at the border.

const A: f64 = -0.75;

fn cubic_weights(t: f64) -> [f64; 4] {
    let near = |x: f64| ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0;
    let far = |x: f64| ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A;
    [far(t + 1.0), near(t), near(1.0 - t), far(2.0 - t)]
}

/// Source index and the four kernel weights for each output position along one axis.
fn axis_taps(output: usize, scale: f64) -> Vec<(isize, [f64; 4])> {
    (0..output)
        .map(|o| {
            let real = (o as f64 + 0.5) / scale - 0.5;
            let base = real.floor();
            (base as isize, cubic_weights(real - base))
        })
        .collect()
}

/// Interpolates a `[m, m, dim]` grid (row-major, channels last) to `[g, g, dim]` the way DINOv2's
/// original `interpolate_pos_encoding` does for a `g` x `g` patch grid.
pub fn interpolate_dinov2(table: &[f32], m: usize, dim: usize, g: usize) -> Vec<f32> {
    let scale = (g as f64 + 0.1) / m as f64;
    // PyTorch computes the output size as floor(input * scale).
    let out = (m as f64 * scale).floor() as usize;
    debug_assert_eq!(out, g);
    let grid = Grid {
        values: table,
        h: m,
        w: m,
        dim,
    };
    bicubic(&grid, (out, out), (scale, scale))
}

/// A `[h, w, dim]` grid of values, row-major, channels last.
pub struct Grid<'a> {
    pub values: &'a [f32],
    pub h: usize,
    pub w: usize,
    pub dim: usize,
}

/// Bicubic resampling of `grid` to `[oh, ow, dim]` (`size` = (oh, ow)) with explicit scale factors
/// `scale` = (sy, sx).
pub fn bicubic(grid: &Grid, size: (usize, usize), scale: (f64, f64)) -> Vec<f32> {
    let Grid {
        values: table,
        h,
        w,
        dim,
    } = *grid;
    let ((oh, ow), (sy, sx)) = (size, scale);
    let ty = axis_taps(oh, sy);
    let tx = axis_taps(ow, sx);
    let at = |y: isize, x: isize, c: usize| {
        let y = y.clamp(0, h as isize - 1) as usize;
        let x = x.clamp(0, w as isize - 1) as usize;
        table[(y * w + x) * dim + c] as f64
    };
    let mut out = vec![0f32; oh * ow * dim];
    for (oy, &(iy, wy)) in ty.iter().enumerate() {
        for (ox, &(ix, wx)) in tx.iter().enumerate() {
            for c in 0..dim {
                let mut acc = 0.0;
                for (ky, wyk) in wy.iter().enumerate() {
                    let mut row = 0.0;
                    for (kx, wxk) in wx.iter().enumerate() {
                        row += wxk * at(iy - 1 + ky as isize, ix - 1 + kx as isize, c);
                    }
                    acc += wyk * row;
                }
                out[(oy * ow + ox) * dim + c] = acc as f32;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_sum_to_one_and_identity_at_integer_positions() {
        for t in [0.0, 0.25, 0.5, 0.9] {
            let w = cubic_weights(t);
            assert!((w.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        }
        assert_eq!(cubic_weights(0.0), [0.0, 1.0, 0.0, 0.0]);
        // Scale 1 reproduces the input.
        let table: Vec<f32> = (0..5 * 5 * 2).map(|v| v as f32 * 0.37).collect();
        let grid = Grid {
            values: &table,
            h: 5,
            w: 5,
            dim: 2,
        };
        let same = bicubic(&grid, (5, 5), (1.0, 1.0));
        for (a, b) in table.iter().zip(&same) {
            assert!((a - b).abs() < 1e-5);
        }
    }

    #[test]
    fn constant_table_stays_constant_to_the_borders() {
        // The kernel sums to one and border indices are clamped, so a constant survives everywhere; the
        // PyTorch fixture test (tests/encoder.rs) checks general values.
        let table = vec![0.75f32; 37 * 37 * 3];
        let out = interpolate_dinov2(&table, 37, 3, 16);
        assert_eq!(out.len(), 16 * 16 * 3);
        assert!(out.iter().all(|v| (v - 0.75).abs() < 1e-6));
    }
}
