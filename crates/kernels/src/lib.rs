//! The direct engine's arithmetic: `y = x · W` over rows, with `W` packed once at load, and
//! the convolutions as the same product over im2col rows (read in place by the AVX-512 and
//! AVX2 kernels, copied out for the portable loop).
//!
//! **Every output is one fused multiply-add chain over `k` in order**, starting from 0 (AVX2
//! may stop a chain at a block of `k` and go on from the stored value: the same chain): the
//! AVX-512 kernel, the AVX2 kernel and the portable loop all compute exactly that, so a row's
//! result does not depend on the batch it came in, its position in it, the number of threads,
//! or which of these CPUs runs it. An evaluation's episodes are then the same bit for bit on
//! every worker of a fleet, whatever the chunking (docs/ARCHITECTURE.md, "Invariants").

mod conv;

pub use conv::{Conv, ConvShape};

/// Columns per packed panel (one AVX-512 register of `f32`).
pub const LANES: usize = 16;

/// A weight matrix `[k, n]` packed for the kernels: panels of [`LANES`] columns (zero-padded),
/// two panels interleaved per `k` where two remain, so one tile reads one stream.
#[derive(Clone, Debug)]
pub struct Packed {
    pub k: usize,
    pub n: usize,
    panels: Vec<f32>,
}

impl Packed {
    fn panel_count(&self) -> usize {
        self.n.div_ceil(LANES)
    }

    /// Panels stored side by side per `k` where panel `p` is: 2 in a pair, 1 for a lone last.
    fn width(&self, p: usize) -> usize {
        if 2 * (p / 2) + 1 < self.panel_count() {
            2
        } else {
            1
        }
    }

    /// Where lane `l` of panel `p` at row `kk` is stored.
    fn index(&self, p: usize, kk: usize, l: usize) -> usize {
        (p / 2) * 2 * self.k * LANES + (kk * self.width(p) + p % 2) * LANES + l
    }

    /// Packs row-major `w` (`[k, n]`).
    pub fn new(w: &[f32], k: usize, n: usize) -> Self {
        assert_eq!(w.len(), k * n, "weight is not [k, n]");
        let mut packed = Self {
            k,
            n,
            panels: vec![],
        };
        packed.panels = vec![0.0; packed.panel_count() * k * LANES];
        for kk in 0..k {
            for o in 0..n {
                let at = packed.index(o / LANES, kk, o % LANES);
                packed.panels[at] = w[kk * n + o];
            }
        }
        packed
    }
}

/// Which instructions run the product, chosen once from what the CPU has.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kernel {
    Avx512,
    Avx2,
    /// `f32::mul_add` loops: any CPU, the same results.
    Portable,
}

impl Kernel {
    pub fn detect() -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                return Kernel::Avx512;
            }
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                return Kernel::Avx2;
            }
        }
        Kernel::Portable
    }

    pub fn name(self) -> &'static str {
        match self {
            Kernel::Avx512 => "avx512",
            Kernel::Avx2 => "avx2",
            Kernel::Portable => "portable",
        }
    }

    /// `y[rows, n] = x[rows, k] · w`, row-major.
    pub fn matmul(self, rows: usize, x: &[f32], w: &Packed, y: &mut [f32]) {
        self.matmul_panels(rows, x, w, 0..w.panel_count(), y);
    }

    /// The columns of panels `panels` of `y[rows, n] = x[rows, k] · w` (`y` full width,
    /// row-major; its other columns untouched). `panels` starts at an even panel and ends at
    /// one or at the last: the kernels read panels in their stored pairs.
    fn matmul_panels(
        self,
        rows: usize,
        x: &[f32],
        w: &Packed,
        panels: std::ops::Range<usize>,
        y: &mut [f32],
    ) {
        assert!(x.len() >= rows * w.k, "x is shorter than rows × k");
        assert!(y.len() >= rows * w.n, "y is shorter than rows × n");
        assert!(
            panels.start.is_multiple_of(2)
                && panels.start <= panels.end
                && (panels.end.is_multiple_of(2) || panels.end == w.panel_count())
                && panels.end <= w.panel_count(),
            "panels {panels:?} split a stored pair"
        );
        #[cfg(target_arch = "x86_64")]
        if let Some(simd) = self.simd() {
            // SAFETY: the instructions are present (`simd` asked) and the bounds and the
            // panel range are checked above.
            unsafe { (simd.panels)(rows, x, w, panels, y) };
            return;
        }
        portable(rows, x, w, panels, y);
    }

    /// `y[rows, n] = x[rows, k] · w` with its panels spread over `threads` threads in whole
    /// pairs: each thread reads its share of the weights once for every row (a split of the
    /// rows would read all of them on each thread, and the paper net's first dense layer is
    /// 18.9 MB). Each output is the same chain as in [`Kernel::matmul`], so the bits do not
    /// change.
    pub fn matmul_parallel(
        self,
        rows: usize,
        x: &[f32],
        w: &Packed,
        y: &mut [f32],
        threads: usize,
    ) {
        use rayon::prelude::*;
        let (count, n) = (w.panel_count(), w.n);
        let per = count.div_ceil(2).div_ceil(threads.max(1)) * 2;
        if per >= count {
            self.matmul(rows, x, w, y);
            return;
        }
        // Each thread's columns land in a buffer of its own (a thread's columns are not one
        // slice of a row-major `y`), copied in after: `rows × n` values, small beside the
        // product.
        let parts: Vec<(std::ops::Range<usize>, Vec<f32>)> = (0..count.div_ceil(per))
            .into_par_iter()
            .map(|t| {
                let panels = t * per..((t + 1) * per).min(count);
                let mut part = vec![0.0; rows * n];
                self.matmul_panels(rows, x, w, panels.clone(), &mut part);
                (panels, part)
            })
            .collect();
        for (panels, part) in parts {
            let cols = panels.start * LANES..(panels.end * LANES).min(n);
            for (dst, src) in y.chunks_exact_mut(n).zip(part.chunks_exact(n)).take(rows) {
                dst[cols.clone()].copy_from_slice(&src[cols.clone()]);
            }
        }
    }
}

/// One SIMD instruction set's kernels (`x86::AVX512`, `x86::AVX2`).
#[cfg(target_arch = "x86_64")]
struct Simd {
    /// A convolution's positions with its im2col rows read in place
    /// (`positions.len() × out_c` rows into `y`).
    conv: unsafe fn(&Conv, &[f32], std::ops::Range<usize>, &mut [f32]),
    /// [`Kernel::matmul_panels`].
    panels: unsafe fn(usize, &[f32], &Packed, std::ops::Range<usize>, &mut [f32]),
}

impl Kernel {
    /// This kernel's SIMD functions, where the CPU has their instructions (asked here, so a
    /// `Kernel` named by hand cannot run what the CPU lacks); `None` for the portable loop.
    #[cfg(target_arch = "x86_64")]
    fn simd(self) -> Option<&'static Simd> {
        use std::arch::is_x86_feature_detected as has;
        match self {
            Kernel::Avx512 if has!("avx512f") => Some(&x86::AVX512),
            Kernel::Avx2 if has!("avx2") && has!("fma") => Some(&x86::AVX2),
            _ => None,
        }
    }
}

fn portable(rows: usize, x: &[f32], w: &Packed, panels: std::ops::Range<usize>, y: &mut [f32]) {
    let (k, n) = (w.k, w.n);
    let cols = panels.start * LANES..(panels.end * LANES).min(n);
    for r in 0..rows {
        let xr = &x[r * k..(r + 1) * k];
        for o in cols.clone() {
            let (p, l) = (o / LANES, o % LANES);
            let mut acc = 0.0f32;
            for (kk, &xv) in xr.iter().enumerate() {
                acc = xv.mul_add(w.panels[w.index(p, kk, l)], acc);
            }
            y[r * n + o] = acc;
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    use super::{Conv, LANES, Packed, Simd};

    pub(super) static AVX512: Simd = Simd {
        conv: conv_avx512,
        panels: panels_avx512,
    };

    pub(super) static AVX2: Simd = Simd {
        conv: conv_avx2,
        panels: panels_avx2,
    };

    /// Copies the first `len` lanes of `v` to `dst`.
    #[inline(always)]
    fn store_lanes(tmp: [f32; LANES], dst: &mut [f32], len: usize) {
        dst[..len].copy_from_slice(&tmp[..len]);
    }

    /// Where a tile's rows read their `k` values.
    pub(super) trait Rows: Copy {
        /// Row `r`'s value `kk`.
        ///
        /// SAFETY: `r` is below the tile's rows and `kk` below `k`, as the source was made for.
        unsafe fn at(self, r: usize, kk: usize) -> f32;
    }

    /// Rows of `k` values one after another from `x`.
    #[derive(Clone, Copy)]
    pub(super) struct Contiguous {
        pub x: *const f32,
        pub k: usize,
    }

    impl Rows for Contiguous {
        #[inline(always)]
        unsafe fn at(self, r: usize, kk: usize) -> f32 {
            unsafe { *self.x.add(r * self.k + kk) }
        }
    }

    /// A convolution's im2col rows read in place: row `r`'s value `kk` is at
    /// `rows[r] + offsets[kk]`, so no im2col copy (and no transpose of the observation) is
    /// made. Each row's window start is a pointer of its own, so a value is one load from a
    /// register pair (the start kept as an index beside `x` cost AVX2's loop a spill per row).
    #[derive(Clone, Copy)]
    pub(super) struct Windows<'a, const R: usize> {
        pub rows: [*const f32; R],
        pub offsets: &'a [u32],
    }

    impl<const R: usize> Rows for Windows<'_, R> {
        #[inline(always)]
        unsafe fn at(self, r: usize, kk: usize) -> f32 {
            unsafe { *self.rows[r].add(*self.offsets.get_unchecked(kk) as usize) }
        }
    }

    /// A convolution's `positions` into `y` in tiles of each height in turn (tallest first,
    /// the last 1), each tile's rows read in place through the row kernel `$rows`. A macro,
    /// not a function taking the kernel, so the kernel is inlined into its caller's
    /// instruction set.
    macro_rules! conv_in_tiles {
        ($rows:ident, [$($tall:literal),+], $conv:expr, $input:expr, $positions:expr, $y:expr) => {{
            let (conv, positions, y) = ($conv, $positions, $y);
            let (x, n) = ($input.as_ptr(), conv.out_c);
            let mut p = positions.start;
            $(
                while positions.end.saturating_sub(p) >= $tall {
                    let y = &mut y[(p - positions.start) * n..];
                    let w = &conv.weight;
                    $rows::<$tall>(windows::<$tall>(conv, x, p), w, 0..w.panel_count(), y);
                    p += $tall;
                }
            )+
        }};
    }

    /// The im2col rows of `R` positions from `p`, read in place from `x`.
    ///
    /// SAFETY: the positions' windows lie in the input `x` points into.
    unsafe fn windows<const R: usize>(conv: &Conv, x: *const f32, p: usize) -> Windows<'_, R> {
        Windows {
            rows: std::array::from_fn(|r| unsafe { x.add(conv.base(p + r)) }),
            offsets: &conv.offsets,
        }
    }

    /// Rows `R` × panels `P` (from panel `p0`) of `y`, reading rows from `x`.
    ///
    /// SAFETY: `x` holds `R` rows of `k` values and `w` has panels `p0..p0 + P`.
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn tile512<const R: usize, const P: usize>(
        x: impl Rows,
        w: &Packed,
        p0: usize,
        y: &mut [f32],
    ) {
        let (k, n) = (w.k, w.n);
        let mut acc = [[_mm512_setzero_ps(); P]; R];
        let base = unsafe { w.panels.as_ptr().add(p0 * k * LANES) };
        for kk in 0..k {
            let mut b = [_mm512_setzero_ps(); P];
            for (p, bp) in b.iter_mut().enumerate() {
                *bp = unsafe { _mm512_loadu_ps(base.add((kk * P + p) * LANES)) };
            }
            for (r, acc_r) in acc.iter_mut().enumerate() {
                let a = _mm512_set1_ps(unsafe { x.at(r, kk) });
                for p in 0..P {
                    acc_r[p] = _mm512_fmadd_ps(a, b[p], acc_r[p]);
                }
            }
        }
        for (r, acc_r) in acc.iter().enumerate() {
            for (p, v) in acc_r.iter().enumerate() {
                let c0 = (p0 + p) * LANES;
                let mut tmp = [0.0f32; LANES];
                unsafe { _mm512_storeu_ps(tmp.as_mut_ptr(), *v) };
                store_lanes(tmp, &mut y[r * n + c0..], LANES.min(n - c0));
            }
        }
    }

    /// `R` rows from `x`, the panels `panels` (a whole number of stored pairs, or ending at
    /// the last panel).
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn rows512<const R: usize>(
        x: impl Rows,
        w: &Packed,
        panels: std::ops::Range<usize>,
        y: &mut [f32],
    ) {
        let mut p0 = panels.start;
        while p0 + 2 <= panels.end {
            unsafe { tile512::<R, 2>(x, w, p0, y) };
            p0 += 2;
        }
        if p0 < panels.end {
            unsafe { tile512::<R, 1>(x, w, p0, y) };
        }
    }

    /// [`super::Kernel::matmul_panels`] with AVX-512F.
    ///
    /// SAFETY: the CPU has AVX-512F; `x` holds `rows × k` values, `y` `rows × n`, and
    /// `panels` is whole stored pairs or ends at the last panel.
    #[target_feature(enable = "avx512f")]
    unsafe fn panels_avx512(
        rows: usize,
        x: &[f32],
        w: &Packed,
        panels: std::ops::Range<usize>,
        y: &mut [f32],
    ) {
        let (k, n) = (w.k, w.n);
        let at = |r0: usize| Contiguous {
            x: unsafe { x.as_ptr().add(r0 * k) },
            k,
        };
        let mut r0 = 0;
        while r0 + 8 <= rows {
            unsafe { rows512::<8>(at(r0), w, panels.clone(), &mut y[r0 * n..]) };
            r0 += 8;
        }
        while r0 + 4 <= rows {
            unsafe { rows512::<4>(at(r0), w, panels.clone(), &mut y[r0 * n..]) };
            r0 += 4;
        }
        while r0 < rows {
            unsafe { rows512::<1>(at(r0), w, panels.clone(), &mut y[r0 * n..]) };
            r0 += 1;
        }
    }

    /// Output positions `positions` of `conv` into `y` (`positions.len() × out_c`), the
    /// im2col rows read in place from `input`.
    ///
    /// SAFETY: the CPU has AVX-512F; every window of `positions` lies in `input` and `y` holds
    /// the rows.
    #[target_feature(enable = "avx512f")]
    unsafe fn conv_avx512(
        conv: &Conv,
        input: &[f32],
        positions: std::ops::Range<usize>,
        y: &mut [f32],
    ) {
        // SAFETY: as this function's.
        unsafe { conv_in_tiles!(rows512, [8, 4, 1], conv, input, positions, y) }
    }

    /// Rows `R` × panels `P` (from panel `p0`) of `y` with AVX2 + FMA, each panel two 8-lane
    /// halves, reading rows from `x`; `y` starts at column `y_col0`.
    ///
    /// SAFETY: as [`tile512`].
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn tile256<const R: usize, const P: usize>(
        x: impl Rows,
        w: &Packed,
        p0: usize,
        y: &mut [f32],
        y_col0: usize,
        ks: std::ops::Range<usize>,
    ) {
        let n = w.n;
        let mut acc = [[[_mm256_setzero_ps(); 2]; P]; R];
        if ks.start > 0 {
            // Each chain goes on from the value the block before it left in `y`: the same
            // sequence of FMAs as one pass over `k`.
            for (r, acc_r) in acc.iter_mut().enumerate() {
                for (p, halves) in acc_r.iter_mut().enumerate() {
                    let c0 = (p0 + p) * LANES;
                    let len = LANES.min(n - c0);
                    let mut tmp = [0.0f32; LANES];
                    tmp[..len].copy_from_slice(&y[r * n + c0 - y_col0..][..len]);
                    *halves = unsafe {
                        [
                            _mm256_loadu_ps(tmp.as_ptr()),
                            _mm256_loadu_ps(tmp.as_ptr().add(8)),
                        ]
                    };
                }
            }
        }
        // Each panel's first value and the step from one `kk` to the next (a lone last panel
        // is not interleaved with a partner).
        let start: [usize; P] = std::array::from_fn(|p| w.index(p0 + p, 0, 0));
        let step: [usize; P] = std::array::from_fn(|p| w.width(p0 + p) * LANES);
        let panels = w.panels.as_ptr();
        for kk in ks {
            let mut b = [[_mm256_setzero_ps(); 2]; P];
            for (p, bp) in b.iter_mut().enumerate() {
                let at = unsafe { panels.add(start[p] + kk * step[p]) };
                *bp = unsafe { [_mm256_loadu_ps(at), _mm256_loadu_ps(at.add(8))] };
            }
            for (r, acc_r) in acc.iter_mut().enumerate() {
                let a = _mm256_set1_ps(unsafe { x.at(r, kk) });
                for p in 0..P {
                    acc_r[p][0] = _mm256_fmadd_ps(a, b[p][0], acc_r[p][0]);
                    acc_r[p][1] = _mm256_fmadd_ps(a, b[p][1], acc_r[p][1]);
                }
            }
        }
        for (r, acc_r) in acc.iter().enumerate() {
            for (p, halves) in acc_r.iter().enumerate() {
                let c0 = (p0 + p) * LANES;
                let mut tmp = [0.0f32; LANES];
                unsafe {
                    _mm256_storeu_ps(tmp.as_mut_ptr(), halves[0]);
                    _mm256_storeu_ps(tmp.as_mut_ptr().add(8), halves[1]);
                }
                store_lanes(tmp, &mut y[r * n + c0 - y_col0..], LANES.min(n - c0));
            }
        }
    }

    /// `R` rows from `x`, the panels `panels` one at a time (a convolution's few panels stay
    /// in L1 while its rows stream past).
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn rows256<const R: usize>(
        x: impl Rows,
        w: &Packed,
        panels: std::ops::Range<usize>,
        y: &mut [f32],
    ) {
        for p in panels {
            unsafe { tile256::<R, 1>(x, w, p, y, 0, 0..w.k) };
        }
    }

    /// One row's columns of panels `panels` into `y`, which holds exactly those columns:
    /// four panels at a time, so eight independent chains hide the FMA's latency (one row
    /// has no other work to overlap).
    ///
    /// SAFETY: the CPU has AVX2 and FMA; `x` holds `k` values.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn row_panels_avx2(
        x: &[f32],
        w: &Packed,
        panels: std::ops::Range<usize>,
        y: &mut [f32],
    ) {
        let col0 = panels.start * LANES;
        let x = Contiguous {
            x: x.as_ptr(),
            k: w.k,
        };
        let mut p0 = panels.start;
        while p0 + 4 <= panels.end {
            unsafe { tile256::<1, 4>(x, w, p0, y, col0, 0..w.k) };
            p0 += 4;
        }
        while p0 < panels.end {
            unsafe { tile256::<1, 1>(x, w, p0, y, col0, 0..w.k) };
            p0 += 1;
        }
    }

    /// [`super::Kernel::matmul_panels`] with AVX2 + FMA.
    ///
    /// SAFETY: the CPU has AVX2 and FMA; `x` holds `rows × k` values and `y` `rows × n`.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn panels_avx2(
        rows: usize,
        x: &[f32],
        w: &Packed,
        panels: std::ops::Range<usize>,
        y: &mut [f32],
    ) {
        if rows == 1 {
            let col0 = panels.start * LANES;
            unsafe { row_panels_avx2(x, w, panels, &mut y[col0..]) };
            return;
        }
        let (k, n) = (w.k, w.n);
        let at = |r0: usize| Contiguous {
            x: unsafe { x.as_ptr().add(r0 * k) },
            k,
        };
        // Panel by panel over every row, `k` in blocks: a block of one panel (64 KB) stays in
        // L2 while all the rows pass, so a weight is read from memory once per call rather
        // than once per four rows (the paper net's first dense layer is 18.9 MB).
        for k0 in (0..k).step_by(K_BLOCK) {
            let ks = k0..(k0 + K_BLOCK).min(k);
            for p in panels.clone() {
                let mut r0 = 0;
                while r0 + 4 <= rows {
                    let y = &mut y[r0 * n..];
                    unsafe { tile256::<4, 1>(at(r0), w, p, y, 0, ks.clone()) };
                    r0 += 4;
                }
                while r0 < rows {
                    let y = &mut y[r0 * n..];
                    unsafe { tile256::<1, 1>(at(r0), w, p, y, 0, ks.clone()) };
                    r0 += 1;
                }
            }
        }
    }

    /// The `k` a matrix product's panels are cut at (one panel's block: 64 KB).
    const K_BLOCK: usize = 1024;

    /// [`conv_avx512`] with AVX2 + FMA.
    ///
    /// SAFETY: the CPU has AVX2 and FMA; every window of `positions` lies in `input` and `y`
    /// holds the rows.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn conv_avx2(
        conv: &Conv,
        input: &[f32],
        positions: std::ops::Range<usize>,
        y: &mut [f32],
    ) {
        // SAFETY: as this function's.
        unsafe { conv_in_tiles!(rows256, [6, 4, 1], conv, input, positions, y) }
    }
}

/// Adds `bias` to every row of `rows` (row length `bias.len()`), then clamps at 0 if `relu`.
pub fn bias_relu(rows: &mut [f32], bias: Option<&[f32]>, relu: bool) {
    match (bias, relu) {
        (Some(b), true) => rows.chunks_exact_mut(b.len()).for_each(|r| {
            r.iter_mut()
                .zip(b)
                .for_each(|(x, b)| *x = (*x + b).max(0.0))
        }),
        (Some(b), false) => rows
            .chunks_exact_mut(b.len())
            .for_each(|r| r.iter_mut().zip(b).for_each(|(x, b)| *x += b)),
        (None, true) => rows.iter_mut().for_each(|x| *x = x.max(0.0)),
        (None, false) => {}
    }
}

/// Writes the im2col rows of output positions `positions` of `conv` on `input` into `col`
/// (`positions.len() × K`, in the weight's row order).
pub fn im2col(conv: &Conv, input: &[f32], positions: std::ops::Range<usize>, col: &mut Vec<f32>) {
    col.clear();
    col.reserve(positions.len() * conv.k());
    for p in positions {
        let base = conv.base(p);
        if conv.input_hwc {
            // A window row is one run of `kw × C` values.
            let run = conv.kw * conv.in_c;
            for di in 0..conv.kh {
                let at = base + di * conv.in_w * conv.in_c;
                col.extend_from_slice(&input[at..at + run]);
            }
        } else {
            col.extend(conv.offsets.iter().map(|&o| input[base + o as usize]));
        }
    }
}

/// Output positions `positions` of `conv` on one observation's `input`, into `dst`
/// (`positions.len() × out_c`, `[H, W, C]` order), with `col` as scratch.
pub fn conv_rows(
    kernel: Kernel,
    conv: &Conv,
    input: &[f32],
    positions: std::ops::Range<usize>,
    dst: &mut [f32],
    col: &mut Vec<f32>,
) {
    let out = &mut dst[..positions.len() * conv.out_c];
    #[cfg(target_arch = "x86_64")]
    if let Some(simd) = kernel.simd() {
        // The last position's window ends furthest in, at its last offset (the window's
        // bottom-right value of the last channel, the largest in either layout): every window
        // lies in `input`. No scan of the offsets per call.
        let last = positions.end.saturating_sub(1);
        let reach = conv.base(last) + conv.offsets.last().map_or(0, |&o| o as usize);
        assert!(
            positions.is_empty() || reach < input.len(),
            "a window past the input"
        );
        // SAFETY: the kernel's instructions are present (`simd` asked); the windows were
        // checked above and `out` holds the positions' rows.
        unsafe { (simd.conv)(conv, input, positions, out) };
        bias_relu(out, Some(&conv.bias), conv.relu);
        return;
    }
    // A block's im2col rows stay in L2 between their writing and their reading (a whole
    // 126×126 observation's are 0.9 MB); the tiling never changes a result.
    for (b, block) in out.chunks_mut(IM2COL_ROWS * conv.out_c).enumerate() {
        let start = positions.start + b * IM2COL_ROWS;
        let rows = block.len() / conv.out_c;
        im2col(conv, input, start..start + rows, col);
        kernel.matmul(rows, col, &conv.weight, block);
    }
    bias_relu(out, Some(&conv.bias), conv.relu);
}

/// im2col rows written and consumed at a time.
const IM2COL_ROWS: usize = 32;

/// `[C, H, W]` → `[H, W, C]` (the chain's layout), into `out`.
pub fn to_hwc(x: &[f32], [c, h, w]: [usize; 3], out: &mut Vec<f32>) {
    out.clear();
    out.resize(c * h * w, 0.0);
    let planes: Vec<&[f32]> = x.chunks_exact(h * w).collect();
    if let [a, b, cc, d] = planes[..] {
        // Four stacked frames (the contract's usual input): no index arithmetic per value.
        let quads = a.iter().zip(b).zip(cc.iter().zip(d));
        for (px, ((a, b), (cc, d))) in out.chunks_exact_mut(4).zip(quads) {
            px.copy_from_slice(&[*a, *b, *cc, *d]);
        }
        return;
    }
    for (ci, plane) in planes.iter().enumerate() {
        for (v, &p) in out.iter_mut().skip(ci).step_by(c).zip(*plane) {
            *v = p;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every kernel this CPU has gives the portable loop's bits, for shapes that exercise
    /// each row and panel remainder.
    #[test]
    fn kernels_agree_bit_for_bit_with_the_portable_loop() {
        let kernels = [Kernel::detect(), Kernel::Avx2, Kernel::Portable];
        for (rows, k, n) in [
            (1, 1, 1),
            (13, 37, 33),
            (9, 300, 64),
            (4, 5, 17),
            (3, 64, 1),
            (1, 300, 100),
            (1, 64, 512),
            // Past one block of `k` (AVX2's `K_BLOCK`), a last block part-full.
            (9, 2_500, 40),
            (1, 2_100, 70),
        ] {
            let x: Vec<f32> = (0..rows * k)
                .map(|i| ((i * 37 % 101) as f32 - 50.0) / 7.0)
                .collect();
            let w: Vec<f32> = (0..k * n)
                .map(|i| ((i * 53 % 97) as f32 - 48.0) / 11.0)
                .collect();
            let packed = Packed::new(&w, k, n);
            let mut want = vec![0.0; rows * n];
            portable(rows, &x, &packed, 0..packed.panel_count(), &mut want);
            // The portable loop is the plain sum, fused.
            for r in 0..rows {
                for o in 0..n {
                    let sum = (0..k).fold(0.0f32, |acc, q| x[r * k + q].mul_add(w[q * n + o], acc));
                    assert_eq!(want[r * n + o].to_bits(), sum.to_bits());
                }
            }
            for kernel in kernels {
                let mut got = vec![f32::NAN; rows * n];
                kernel.matmul(rows, &x, &packed, &mut got);
                let bits = |v: &[f32]| v.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&got), bits(&want), "{kernel:?} on {rows}×{k}×{n}");
                for threads in [2, 3] {
                    let mut spread = vec![f32::NAN; rows * n];
                    kernel.matmul_parallel(rows, &x, &packed, &mut spread, threads);
                    assert_eq!(
                        bits(&spread),
                        bits(&want),
                        "{kernel:?} on {rows}×{k}×{n} spread over {threads} threads"
                    );
                }
            }
        }
    }

    /// A convolution's rows read in place (AVX-512, AVX2) are the bits of its im2col rows
    /// through the portable loop, on an `[H, W, C]` input and on a `[C, H, W]` one (each
    /// kernel's tiles of 8, 6, 4 and 1 rows met), and both layouts agree on the same tensor.
    #[test]
    fn convolutions_read_in_place_give_the_im2col_bits_in_either_layout() {
        let (c, h, w, oc, kh, kw, s) = (3, 11, 13, 20, 3, 4, 2);
        let chw: Vec<f32> = (0..c * h * w)
            .map(|i| ((i * 29 % 89) as f32 - 44.0) / 13.0)
            .collect();
        let mut hwc = vec![];
        to_hwc(&chw, [c, h, w], &mut hwc);
        let k = c * kh * kw;
        let weight: Vec<f32> = (0..k * oc)
            .map(|i| ((i * 41 % 83) as f32 - 41.0) / 9.0)
            .collect();
        let conv = |input_hwc: bool| {
            let shape = ConvShape {
                in_chw: [c, h, w],
                out_c: oc,
                kernel: [kh, kw],
                stride: [s, s],
            };
            let bias = (0..oc).map(|o| o as f32 / 10.0).collect();
            Conv::new(shape, Packed::new(&weight, k, oc), bias, true, input_hwc).unwrap()
        };
        let bits = |v: &[f32]| v.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
        let (in_hwc, in_chw) = (conv(true), conv(false));
        let positions = in_hwc.positions();
        let run = |kernel: Kernel, conv: &Conv, input: &[f32], range: std::ops::Range<usize>| {
            let mut out = vec![f32::NAN; range.len() * oc];
            conv_rows(kernel, conv, input, range, &mut out, &mut vec![]);
            out
        };
        let want = run(Kernel::Portable, &in_hwc, &hwc, 0..positions);
        for kernel in [Kernel::detect(), Kernel::Avx2, Kernel::Portable] {
            for (conv, input) in [(&in_hwc, &hwc), (&in_chw, &chw)] {
                let got = run(kernel, conv, input, 0..positions);
                assert_eq!(
                    bits(&got),
                    bits(&want),
                    "{kernel:?}, hwc {}",
                    conv.input_hwc
                );
                // Ranges that start inside: 21 rows (AVX-512 8 + 8 + 4 + 1, AVX2 6 + 6 + 6 +
                // 1 + 1 + 1) and 10 (8 + 1 + 1, 6 + 4): those positions' rows.
                for range in [3..positions - 1, 5..15] {
                    let part = run(kernel, conv, input, range.clone());
                    let want = &want[range.start * oc..range.end * oc];
                    assert_eq!(bits(&part), bits(want), "{kernel:?}, {range:?}");
                }
            }
        }
    }
}
