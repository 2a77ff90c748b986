//! The trainable network (burn, with autodiff, on the device it is given: Flex, libtorch with
//! the `tch` feature or a GPU with `wgpu`) and its conversion to and from the engine-independent [`CnnWeights`],
//! which the ONNX exporter writes.
//!
//! burn's `Linear` stores its weight `[in, out]`; cptrl's weights (and ONNX's `Gemm` with
//! `transB = 1`, and PyTorch) store `[out, in]`: the conversion transposes both ways.

use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{Linear, LinearConfig, PaddingConfig2d};
use burn::prelude::*;
use burn::tensor::TensorData;
use burn::tensor::activation::relu;

use cptrl_policy::build::{CnnSpec, CnnWeights, Param};

/// The paper's CNN as a burn module.
#[derive(Module, Debug)]
pub struct Net {
    convs: Vec<Conv2d>,
    fc: Linear,
    policy: Linear,
    value: Linear,
}

fn tensor<const D: usize>(p: &Param, device: &Device) -> Tensor<D> {
    Tensor::from_data(TensorData::new(p.data.clone(), p.shape.clone()), device)
}

/// A trainable parameter holding `t` whose id is the next position.
fn positioned<const D: usize>(next_id: &mut u64, t: Tensor<D>) -> burn::module::Param<Tensor<D>> {
    *next_id += 1;
    let mut p = burn::module::Param::from_tensor(t);
    p.id = burn::module::ParamId::from(*next_id);
    p
}

fn param_of<const D: usize>(t: Tensor<D>) -> Param {
    let shape = t.dims().to_vec();
    Param {
        shape,
        data: t.into_data().try_to_vec::<f32>().expect("float tensor"),
    }
}

impl Net {
    /// The network holding `w` (initialise with [`CnnWeights::random`] for PyTorch's init).
    /// Its parameters' ids are their positions (1, 2, … in layer order, weight before bias),
    /// not burn's random ones, so an optimiser state saved against one such network loads into
    /// another built from the same spec: a resumed run's Adam finds its moments.
    pub fn from_weights(w: &CnnWeights, device: &Device) -> Self {
        let mut next_id = 0u64;
        let s = &w.spec;
        let mut in_c = s.frames;
        let convs = s
            .convs
            .iter()
            .zip(&w.convs)
            .map(|(c, (wt, b))| {
                let mut conv = Conv2dConfig::new([in_c, c.out_channels], [c.kernel, c.kernel])
                    .with_stride([c.stride, c.stride])
                    .init(device);
                conv.weight = positioned(&mut next_id, tensor(wt, device));
                conv.bias = Some(positioned(&mut next_id, tensor(b, device)));
                in_c = c.out_channels;
                conv
            })
            .collect();
        let mut linear = |(wt, b): &(Param, Param)| {
            let mut l = LinearConfig::new(wt.shape[1], wt.shape[0]).init(device);
            l.weight = positioned(&mut next_id, tensor(&wt.transposed(), device));
            l.bias = Some(positioned(&mut next_id, tensor(b, device)));
            l
        };
        Self {
            convs,
            fc: linear(&w.fc),
            policy: linear(&w.policy),
            value: linear(&w.value),
        }
    }

    /// The weights in cptrl's layout.
    pub fn to_weights(&self, spec: &CnnSpec) -> CnnWeights {
        let linear = |l: &Linear| {
            (
                param_of(l.weight.val()).transposed(),
                param_of(l.bias.as_ref().expect("biased").val()),
            )
        };
        CnnWeights {
            spec: spec.clone(),
            convs: self
                .convs
                .iter()
                .map(|c| {
                    (
                        param_of(c.weight.val()),
                        param_of(c.bias.as_ref().expect("biased").val()),
                    )
                })
                .collect(),
            fc: linear(&self.fc),
            policy: linear(&self.policy),
            value: linear(&self.value),
        }
    }

    /// `(logits [N, A], value [N, 1], features [N, F])` of `obs` `[N, C, H, W]`.
    pub fn forward(&self, obs: Tensor<4>) -> (Tensor<2>, Tensor<2>, Tensor<2>) {
        let first_by_matmul = obs.device().without_autodiff() == Device::flex();
        let mut x = obs;
        for (i, conv) in self.convs.iter().enumerate() {
            x = relu(if i == 0 && first_by_matmul {
                conv_by_matmul(conv, x)
            } else {
                conv.forward(x)
            });
        }
        let features = relu(self.fc.forward(x.flatten::<2>(1, 3)));
        (
            self.policy.forward(features.clone()),
            self.value.forward(features.clone()),
            features,
        )
    }
}

/// `conv` of `x` `[N, C, H, W]` as im2col (two unfolds, one copy) and one matrix product.
///
/// On Flex the network's first convolution runs this way. Flex sends a convolution with at most
/// 4 input and 16 output channels (the `cpu` net's first) to a direct kernel that re-reads the
/// input once per output channel: 70 % of a training step's time in a profile, the step at
/// 0.25–0.28× PyTorch's. The product is burn's gemm, and the input (the observations) carries no
/// gradient, so the unfolds' backward (a slice-add per window) never runs. Measured at batch 256,
/// interleaved on 2 cores: the `cpu` net's step 740–810 samples/s → 2,400–2,900, the `paper`
/// net's 380–440 → 600–680 (its first convolution was already im2col inside Flex, with a copy to
/// NHWC first). The later convolutions stay Flex's own: by matmul their input gradients' slice-adds
/// made the step slower (`paper` 420–450 with all three). libtorch's own convolution is faster
/// than this on every layer (its `cpu` step 4,500 → 6,700 samples/s with none by matmul). wgpu
/// keeps its own GPU kernels too (not measured against this: no GPU here).
fn conv_by_matmul(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    // The nets' convolutions are unpadded, undilated and ungrouped (`Net::from_weights`).
    debug_assert!(
        conv.padding == PaddingConfig2d::Valid && conv.dilation == [1, 1] && conv.groups == 1
    );
    let ([kh, kw], [sh, sw]) = (conv.kernel_size, conv.stride);
    let [n, c, _, _] = x.dims();
    // [N, C, OH, OW, KH, KW]: window (oh, ow) of channel c, in the weight's (C, KH, KW) order.
    let cols: Tensor<6> = x.unfold::<5, _>(2, kh, sh).unfold(3, kw, sw);
    let [_, _, oh, ow, _, _] = cols.dims();
    let cols = cols
        .permute([0, 2, 3, 1, 4, 5])
        .reshape([n * oh * ow, c * kh * kw]);
    let w = conv.weight.val();
    let o = w.dims()[0];
    let mut y = cols.matmul(w.reshape([o, c * kh * kw]).transpose());
    if let Some(b) = &conv.bias {
        y = y + b.val().unsqueeze::<2>();
    }
    y.reshape([n, oh, ow, o]).permute([0, 3, 1, 2])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ramp(len: usize, mul: usize) -> Vec<f32> {
        (0..len)
            .map(|k| ((k * mul) % 97) as f32 / 48.5 - 1.0)
            .collect()
    }

    /// `(output, weight gradient, bias gradient)` of `conv` on `x` by `f`, the loss being the
    /// output's inner product with a fixed ramp (so every output element's gradient differs).
    fn run(
        conv: &Conv2d,
        x: &Tensor<4>,
        f: fn(&Conv2d, Tensor<4>) -> Tensor<4>,
    ) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let y = f(conv, x.clone());
        let len = y.dims().iter().product();
        let probe = Tensor::<1>::from_data(TensorData::new(ramp(len, 13), [len]), &y.device());
        let loss = (y.clone().flatten::<1>(0, 3) * probe).sum();
        let grads = loss.backward();
        let vec = |t: Tensor<4>| t.into_data().try_to_vec::<f32>().unwrap();
        let gw = conv.weight.grad(&grads).unwrap();
        let gb = conv.bias.as_ref().unwrap().grad(&grads).unwrap();
        (vec(y), vec(gw), gb.into_data().try_to_vec::<f32>().unwrap())
    }

    fn close(a: &[f32], b: &[f32]) -> bool {
        a.len() == b.len()
            && a.iter()
                .zip(b)
                .all(|(x, y)| (x - y).abs() <= 1e-4 * (1.0 + y.abs()))
    }

    #[test]
    fn a_convolution_by_matmul_is_burns_convolution_forward_and_backward() {
        let device = Device::flex().autodiff();
        // Both nets' first-layer geometries, and one whose windows leave input rows unused.
        for (c_in, c_out, k, s, hw) in [(4, 16, 8, 4, 24), (4, 32, 12, 6, 30), (3, 5, 4, 2, 11)] {
            let conv = Conv2dConfig::new([c_in, c_out], [k, k])
                .with_stride([s, s])
                .init(&device);
            let len = 2 * c_in * hw * hw;
            let x =
                Tensor::<4>::from_data(TensorData::new(ramp(len, 7), [2, c_in, hw, hw]), &device);
            let by_matmul = run(&conv, &x, conv_by_matmul);
            let burns = run(&conv, &x, |c, x| c.forward(x));
            assert!(
                close(&by_matmul.0, &burns.0),
                "output, kernel {k} stride {s}"
            );
            assert!(close(&by_matmul.1, &burns.1), "weight gradient, kernel {k}");
            assert!(close(&by_matmul.2, &burns.2), "bias gradient, kernel {k}");
        }
    }
}
