//! Reference of `glsl/clip/softmax_fwd.comp` and `softmax_bwd.comp`, the softmax of attention.

use crate::gpu::kernels::{softmax_bwd, softmax_fwd};

/// The columns row `row` of a `width`-wide softmax sees: all of them, or with the causal mask
/// (the text tower's) columns `0..=q` where `q = row mod width` is the row's query token, so
/// that a stack of square `[tokens, tokens]` score matrices, one per head, is masked alike.
pub fn seen(row: usize, width: usize, causal: bool) -> usize {
    if causal {
        row % width + 1
    } else {
        width
    }
}

/// The buffers of `softmax_fwd.comp`: `x` and `y` are `[rows][width]`.
pub struct SoftmaxFwd<'a> {
    /// Scores, `[rows][width]`.
    pub x: &'a [f32],
    /// Probabilities, `[rows][width]`; masked columns are 0.
    pub y: &'a mut [f32],
}

/// `softmax_fwd.comp`: y = softmax(scale·x) over the columns each row sees, with the row's
/// largest scaled value taken out before `exp`; the masked columns get 0.
pub fn softmax_fwd(b: SoftmaxFwd<'_>, push: &softmax_fwd::Push) {
    let width = push.width as usize;
    for row in 0..push.rows as usize {
        let at = row * width;
        let n = seen(row, width, push.causal != 0);
        let x = &b.x[at..at + n];
        let max = x
            .iter()
            .map(|&v| push.scale * v)
            .fold(f32::NEG_INFINITY, f32::max);
        let y = &mut b.y[at..at + width];
        let mut total = 0.0;
        for (yi, &xi) in y.iter_mut().zip(x) {
            *yi = (push.scale * xi - max).exp();
            total += *yi;
        }
        for yi in &mut y[..n] {
            *yi /= total;
        }
        y[n..].fill(0.0);
    }
}

/// The buffers of `softmax_bwd.comp`: the forward's output `y`, and `dy`, `dx`, all
/// `[rows][width]`.
pub struct SoftmaxBwd<'a> {
    /// Forward output probabilities, `[rows][width]`.
    pub y: &'a [f32],
    /// Gradient with respect to `y`, `[rows][width]`.
    pub dy: &'a [f32],
    /// Gradient with respect to the forward input `x`, `[rows][width]`, overwritten.
    pub dx: &'a mut [f32],
}

/// `softmax_bwd.comp`: dx = scale·y·(dy − Σ y·dy) per row. The masked columns have y = 0, so
/// their dx is 0 without a mask of its own.
pub fn softmax_bwd(b: SoftmaxBwd<'_>, push: &softmax_bwd::Push) {
    let width = push.width as usize;
    for row in 0..push.rows as usize {
        let at = row * width;
        let (y, dy) = (&b.y[at..at + width], &b.dy[at..at + width]);
        let dot: f32 = y.iter().zip(dy).map(|(a, b)| a * b).sum();
        for i in 0..width {
            b.dx[at + i] = push.scale * y[i] * (dy[i] - dot);
        }
    }
}
