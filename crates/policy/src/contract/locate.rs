//! Where a graph's trainable head is: the one node producing the logits, a `Gemm` or a
//! `MatMul` + `Add` of the features, whose weight and bias are initializers of their own.

use std::collections::HashMap;

use tract_onnx::pb;

use super::{HeadLocation, OUT_FEATURES, OUT_LOGITS, attr_float, attr_int, bad};
use crate::PolicyError;

/// Follows `logits` back one node: a Gemm, or an Add of a MatMul, from `features` with
/// initializer parameters.
pub(super) fn find_head(
    graph: &pb::GraphProto,
    inits: &HashMap<&str, &pb::TensorProto>,
    actions: usize,
    features: usize,
) -> Result<HeadLocation, PolicyError> {
    let node = producer(graph, OUT_LOGITS)
        .ok_or_else(|| bad(format!("no node produces {OUT_LOGITS:?}")))?;
    let head = match node.op_type.as_str() {
        "Gemm" => gemm_head(node)?,
        "Add" => matmul_add_head(graph, node)?,
        op => {
            return Err(bad(format!(
                "the head (the node producing {OUT_LOGITS:?}) must be Gemm or MatMul+Add, found {op}"
            )));
        }
    };
    check_shapes(&head, inits, actions, features)?;
    // The head's parameters must be its own: Stage 2 rewrites them in place.
    let users = |name: &str| {
        graph
            .node
            .iter()
            .filter(|n| n.input.iter().any(|i| i == name))
            .count()
    };
    if users(&head.weight) != 1 || users(&head.bias) != 1 {
        return Err(bad("the head's parameters are shared with another node"));
    }
    Ok(head)
}

fn producer<'g>(graph: &'g pb::GraphProto, name: &str) -> Option<&'g pb::NodeProto> {
    graph
        .node
        .iter()
        .find(|n| n.output.iter().any(|o| o == name))
}

/// `Gemm(features, weight, bias)` with no scaling and the features untransposed.
fn gemm_head(node: &pb::NodeProto) -> Result<HeadLocation, PolicyError> {
    if node.input.len() != 3 || node.input[0] != OUT_FEATURES {
        return Err(bad(format!(
            "the head Gemm {:?} must take ({OUT_FEATURES}, weight, bias)",
            node.name
        )));
    }
    if attr_int(node, "transA", 0) != 0
        || attr_float(node, "alpha", 1.0) != 1.0
        || attr_float(node, "beta", 1.0) != 1.0
    {
        return Err(bad(format!(
            "the head Gemm {:?} must have transA = 0, alpha = beta = 1",
            node.name
        )));
    }
    Ok(HeadLocation {
        weight: node.input[1].clone(),
        bias: node.input[2].clone(),
        transposed: attr_int(node, "transB", 0) == 1,
    })
}

/// `Add(MatMul(features, weight), bias)`, the operands of the `Add` in either order.
fn matmul_add_head(
    graph: &pb::GraphProto,
    node: &pb::NodeProto,
) -> Result<HeadLocation, PolicyError> {
    let mm = node
        .input
        .iter()
        .find_map(|i| producer(graph, i).filter(|n| n.op_type == "MatMul"))
        .ok_or_else(|| {
            bad(format!(
                "the head Add {:?} must add a bias to a MatMul of {OUT_FEATURES}",
                node.name
            ))
        })?;
    if mm.input.len() != 2 || mm.input[0] != OUT_FEATURES {
        return Err(bad(format!(
            "the head MatMul {:?} must take ({OUT_FEATURES}, weight)",
            mm.name
        )));
    }
    let bias = node
        .input
        .iter()
        .find(|i| **i != mm.output[0])
        .cloned()
        .ok_or_else(|| bad("the head Add has no bias"))?;
    Ok(HeadLocation {
        weight: mm.input[1].clone(),
        bias,
        transposed: false,
    })
}

/// The weight is `features × actions` (or its transpose) and the bias holds `actions` values.
fn check_shapes(
    head: &HeadLocation,
    inits: &HashMap<&str, &pb::TensorProto>,
    actions: usize,
    features: usize,
) -> Result<(), PolicyError> {
    let shape_of = |name: &str| -> Result<Vec<i64>, PolicyError> {
        inits
            .get(name)
            .map(|t| t.dims.clone())
            .ok_or_else(|| bad(format!("head parameter {name:?} is not an initializer")))
    };
    let (weight, bias) = (&head.weight, &head.bias);
    let w_shape = shape_of(weight)?;
    let expect: Vec<i64> = if head.transposed {
        vec![actions as i64, features as i64]
    } else {
        vec![features as i64, actions as i64]
    };
    if w_shape != expect {
        return Err(bad(format!(
            "head weight {weight:?} has shape {w_shape:?}, expected {expect:?}"
        )));
    }
    if shape_of(bias)?.iter().product::<i64>() != actions as i64 {
        return Err(bad(format!(
            "head bias {bias:?} must hold {actions} values"
        )));
    }
    Ok(())
}
