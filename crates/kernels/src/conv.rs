//! A convolution's geometry and packed weights, as the kernels read them.

use crate::Packed;

/// A convolution (stride, no padding, no dilation, one group) with a fused ReLU. Its input and
/// output are `[H, W, C]` (the engine transposes the graph's `[C, H, W]` input once), so one
/// im2col row is `kh` contiguous runs of `kw · C` values.
#[derive(Clone, Debug)]
pub struct Conv {
    pub in_c: usize,
    pub in_h: usize,
    pub in_w: usize,
    pub out_c: usize,
    pub out_h: usize,
    pub out_w: usize,
    pub kh: usize,
    pub kw: usize,
    pub sh: usize,
    pub sw: usize,
    /// `[K, out_c]`, `K` in im2col's `[kh, kw, C]` order.
    pub weight: Packed,
    pub bias: Vec<f32>,
    pub relu: bool,
    /// The input's layout: `[H, W, C]` (an earlier convolution's output), or `[C, H, W]` (the
    /// observation itself, read in place by the first convolution: no transpose).
    pub input_hwc: bool,
    /// Where each of the `K` values of an output position's im2col row sits in the input,
    /// relative to [`Conv::base`].
    pub offsets: Vec<u32>,
}

impl Conv {
    /// Length of one im2col row.
    pub fn k(&self) -> usize {
        self.in_c * self.kh * self.kw
    }

    pub fn positions(&self) -> usize {
        self.out_h * self.out_w
    }

    pub fn out_len(&self) -> usize {
        self.positions() * self.out_c
    }

    /// A convolution of `shape` (a valid geometry: the kernel fits the input, strides ≥ 1) with
    /// its window offsets; `None` when an offset does not fit in `u32`.
    pub fn new(
        shape: ConvShape,
        weight: Packed,
        bias: Vec<f32>,
        relu: bool,
        input_hwc: bool,
    ) -> Option<Self> {
        let ([in_c, in_h, in_w], [kh, kw], [sh, sw]) = (shape.in_chw, shape.kernel, shape.stride);
        let mut conv = Conv {
            in_c,
            in_h,
            in_w,
            out_c: shape.out_c,
            out_h: (in_h - kh) / sh + 1,
            out_w: (in_w - kw) / sw + 1,
            kh,
            kw,
            sh,
            sw,
            weight,
            bias,
            relu,
            input_hwc,
            offsets: vec![],
        };
        conv.offsets = conv.window_offsets()?;
        Some(conv)
    }

    /// Where output position `p`'s window starts in the input.
    pub fn base(&self, p: usize) -> usize {
        let (i, j) = (p / self.out_w, p % self.out_w);
        let (row, col) = if self.input_hwc {
            (self.in_w * self.in_c, self.in_c)
        } else {
            (self.in_w, 1)
        };
        i * self.sh * row + j * self.sw * col
    }

    /// [`Conv::offsets`] for an input in the layout `input_hwc` says, `K` in `[kh, kw, C]`
    /// order. `None` when an offset does not fit in `u32` (a 16 GiB input).
    fn window_offsets(&self) -> Option<Vec<u32>> {
        let (c, h, w) = (self.in_c, self.in_h, self.in_w);
        let mut offsets = Vec::with_capacity(self.k());
        for di in 0..self.kh {
            for dj in 0..self.kw {
                for ci in 0..c {
                    let at = if self.input_hwc {
                        (di * w + dj) * c + ci
                    } else {
                        (ci * h + di) * w + dj
                    };
                    offsets.push(u32::try_from(at).ok()?);
                }
            }
        }
        Some(offsets)
    }
}

/// A convolution's geometry: `[C, H, W]` in, `out_c` channels out, `[kh, kw]`, `[sh, sw]`.
pub struct ConvShape {
    pub in_chw: [usize; 3],
    pub out_c: usize,
    pub kernel: [usize; 2],
    pub stride: [usize; 2],
}
