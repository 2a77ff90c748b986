//! The trainable network (burn, Flex CPU backend with autodiff) and its conversion to and from
//! the engine-independent [`CnnWeights`], which the ONNX exporter writes.
//!
//! burn's `Linear` stores its weight `[in, out]`; cptrl's weights (and ONNX's `Gemm` with
//! `transB = 1`, and PyTorch) store `[out, in]`: the conversion transposes both ways.

use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{Linear, LinearConfig};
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
        let mut x = obs;
        for conv in &self.convs {
            x = relu(conv.forward(x));
        }
        let features = relu(self.fc.forward(x.flatten::<2>(1, 3)));
        (
            self.policy.forward(features.clone()),
            self.value.forward(features.clone()),
            features,
        )
    }
}
