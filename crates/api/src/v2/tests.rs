//! Hand-worked requests and responses of the Open Inference Protocol's JSON and binary forms.
//! (Triton's own client checks the same against a live server: `tests/kserve`.)

use serde_json::{Value, json};

use super::OutputName;
use super::request::{InferRequest, decode_infer};
use super::response::{Tensor, encode};
use crate::ApiError;

/// One observation of this shape has 4 values.
const CHW: [usize; 3] = [1, 2, 2];

fn json_request(v: Value) -> Result<InferRequest, ApiError> {
    let bytes = v.to_string().into_bytes();
    decode_infer(&mut bytes.as_slice(), None, CHW)
}

/// A binary request: `header` as JSON, then `tail`.
fn binary_request(header: Value, tail: &[u8]) -> Result<InferRequest, ApiError> {
    let mut body = header.to_string().into_bytes();
    let len = body.len() as u64;
    body.extend_from_slice(tail);
    decode_infer(&mut body.as_slice(), Some(len), CHW)
}

fn field_of(e: ApiError) -> String {
    match e {
        ApiError::Invalid { field, .. } => field,
        other => panic!("expected an invalid field, got {other:?}"),
    }
}

fn obs_input(shape: Value, datatype: &str, data: Value) -> Value {
    json!({ "name": "obs", "shape": shape, "datatype": datatype, "data": data })
}

#[test]
fn flat_and_nested_fp32_data_decode_alike() {
    let flat = json_request(json!({
        "id": "r1",
        "inputs": [obs_input(json!([2, 1, 2, 2]), "FP32", json!([0.0, 0.25, 0.5, 1.0, 1, 0, 0.75, 0.125]))]
    }))
    .unwrap();
    assert_eq!(flat.n, 2);
    assert_eq!(flat.obs, [0.0, 0.25, 0.5, 1.0, 1.0, 0.0, 0.75, 0.125]);
    assert_eq!(flat.id.as_deref(), Some("r1"));
    let all: Vec<_> = OutputName::ALL.iter().map(|&o| (o, false)).collect();
    assert_eq!(flat.outputs, all, "no outputs asked: all three, as JSON");

    let nested = json_request(json!({
        "inputs": [obs_input(json!([2, 1, 2, 2]), "FP32",
            json!([[[[0.0, 0.25], [0.5, 1.0]]], [[[1, 0], [0.75, 0.125]]]]))]
    }))
    .unwrap();
    assert_eq!(nested.obs, flat.obs);
}

#[test]
fn uint8_is_scaled_by_one_over_255() {
    let r = json_request(json!({
        "inputs": [obs_input(json!([1, 1, 2, 2]), "UINT8", json!([0, 51, 255, 1]))]
    }))
    .unwrap();
    assert_eq!(r.obs, [0.0, 0.2, 1.0, 1.0 / 255.0]);
    let e = json_request(json!({
        "inputs": [obs_input(json!([1, 1, 2, 2]), "UINT8", json!([0, 51, 256, 1]))]
    }))
    .unwrap_err();
    assert_eq!(field_of(e), "inputs[0].data");
    let e = json_request(json!({
        "inputs": [obs_input(json!([1, 1, 2, 2]), "UINT8", json!([0, 0.5, 1, 1]))]
    }))
    .unwrap_err();
    assert_eq!(field_of(e), "inputs[0].data");
}

#[test]
fn binary_inputs_follow_the_json_header() {
    let values = [0.5f32, 0.25, 1.0, 0.0];
    let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    let r = binary_request(
        json!({
            "inputs": [{ "name": "obs", "shape": [1, 1, 2, 2], "datatype": "FP32",
                         "parameters": { "binary_data_size": 16 } }],
            "parameters": { "binary_data_output": true, "sequence_id": 0 },
            "outputs": [{ "name": "value" }, { "name": "logits", "parameters": { "binary_data": false } }]
        }),
        &bytes,
    )
    .unwrap();
    assert_eq!(r.obs, values);
    assert_eq!(
        r.outputs,
        [(OutputName::Value, true), (OutputName::Logits, false)],
        "binary_data_output is the default each output may override"
    );

    let r = binary_request(
        json!({ "inputs": [{ "name": "obs", "shape": [1, 1, 2, 2], "datatype": "UINT8",
                             "parameters": { "binary_data_size": 4 } }] }),
        &[255, 0, 51, 102],
    )
    .unwrap();
    assert_eq!(r.obs, [1.0, 0.0, 0.2, 0.4]);
}

#[test]
fn binary_framing_errors_name_what_is_wrong() {
    let header = |size: u64| {
        json!({ "inputs": [{ "name": "obs", "shape": [1, 1, 2, 2], "datatype": "FP32",
                             "parameters": { "binary_data_size": size } }] })
    };
    let bytes = [0u8; 16];
    let size_field = "inputs[0].parameters.binary_data_size";
    assert_eq!(
        field_of(binary_request(header(12), &bytes[..12]).unwrap_err()),
        size_field
    );
    assert_eq!(
        field_of(binary_request(header(16), &bytes[..12]).unwrap_err()),
        size_field
    );
    let mut long = bytes.to_vec();
    long.push(0);
    assert_eq!(
        field_of(binary_request(header(16), &long).unwrap_err()),
        "body"
    );
    // Binary data without the header that says where the JSON ends.
    let e = json_request(header(16)).unwrap_err();
    assert_eq!(field_of(e), "Inference-Header-Content-Length");
    // A NaN cannot come as JSON, but can as bytes.
    let nan: Vec<u8> = [0.0f32, f32::NAN, 0.0, 0.0]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    assert_eq!(
        field_of(binary_request(header(16), &nan).unwrap_err()),
        "inputs[0].data"
    );
}

#[test]
fn invalid_requests_name_the_field() {
    let good = || obs_input(json!([1, 1, 2, 2]), "FP32", json!([0, 0, 0, 0]));
    let cases = [
        (json!({ "inputs": [] }), "inputs"),
        (json!({ "inputs": [good(), good()] }), "inputs"),
        (json!({ "inputs": [good()], "extra": 1 }), "extra"),
        (json!({ "inputs": [good()], "id": "x".repeat(300) }), "id"),
        (json!({ "inputs": [good()], "model_name": 7 }), "model_name"),
        (
            json!({ "inputs": [obs_input(json!([1, 1, 2, 2]), "FP32", json!([0, 0, 0]))] }),
            "inputs[0].data",
        ),
        (
            json!({ "inputs": [obs_input(json!([1, 1, 2, 2]), "FP32", json!([0, 0, 0, 1.5]))] }),
            "inputs[0].data",
        ),
        (
            json!({ "inputs": [obs_input(json!([1, 2, 2, 1]), "FP32", json!([0, 0, 0, 0]))] }),
            "inputs[0].shape",
        ),
        (
            json!({ "inputs": [obs_input(json!([257, 1, 2, 2]), "FP32", json!([0]))] }),
            "inputs[0].shape",
        ),
        (
            json!({ "inputs": [obs_input(json!([1, 2, 2]), "FP32", json!([0, 0, 0, 0]))] }),
            "inputs[0].shape",
        ),
        (
            json!({ "inputs": [obs_input(json!([1, 1, 2, 2]), "INT64", json!([0, 0, 0, 0]))] }),
            "inputs[0].datatype",
        ),
        (
            json!({ "inputs": [{ "name": "x", "shape": [1, 1, 2, 2], "datatype": "FP32", "data": [0, 0, 0, 0] }] }),
            "inputs[0].name",
        ),
        (
            json!({ "inputs": [{ "name": "obs", "shape": [1, 1, 2, 2], "datatype": "FP32" }] }),
            "inputs[0].data",
        ),
        (
            json!({ "inputs": [{ "name": "obs", "shape": [1, 1, 2, 2], "datatype": "FP32", "data": [0, 0, 0, 0], "dims": 1 }] }),
            "inputs[0].dims",
        ),
        (
            json!({ "inputs": [obs_input(json!([1, 1, 2, 2]), "FP32", json!(0))] }),
            "inputs[0].data",
        ),
        (
            json!({ "inputs": [good()], "outputs": [{ "name": "probs" }] }),
            "outputs[0].name",
        ),
        (
            json!({ "inputs": [good()], "outputs": [{ "name": "value" }, { "name": "value" }] }),
            "outputs[1].name",
        ),
        (
            json!({ "inputs": [good()], "outputs": [{ "name": "logits", "parameters": { "classification": 3 } }] }),
            "outputs[0].parameters.classification",
        ),
    ];
    for (body, field) in cases {
        let e = json_request(body.clone()).expect_err(&body.to_string());
        assert_eq!(field_of(e), field, "{body}");
    }
}

#[test]
fn data_past_a_full_batch_is_refused_as_it_arrives() {
    // 256 observations of 4 values is the cap: one more value stops the parse there.
    let data: Vec<u8> = std::iter::repeat_n(0u8, 256 * 4 + 1).collect();
    let e = json_request(json!({
        "inputs": [obs_input(json!([256, 1, 2, 2]), "UINT8", json!(data))]
    }))
    .unwrap_err();
    match e {
        ApiError::Invalid { field, detail } => {
            assert_eq!(field, "inputs[0].data");
            assert!(detail.contains("more values than a batch"), "{detail}");
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn responses_are_json_or_a_header_and_raw_bytes() {
    let tensors = |binary_value: bool| {
        vec![
            Tensor {
                name: OutputName::Logits,
                width: 2,
                values: vec![0.5, -1.25, 3.0, 0.1],
                binary: false,
            },
            Tensor {
                name: OutputName::Value,
                width: 1,
                values: vec![0.75, -2.0],
                binary: binary_value,
            },
        ]
    };
    let e = encode("safe", "abc", Some("r9"), 2, &tensors(false));
    assert_eq!(e.header_len, None);
    let v: Value = serde_json::from_slice(&e.body).unwrap();
    assert_eq!(
        v,
        json!({ "model_name": "safe", "model_version": "abc", "id": "r9", "outputs": [
            { "name": "logits", "datatype": "FP32", "shape": [2, 2], "data": [0.5, -1.25, 3.0, 0.1] },
            { "name": "value", "datatype": "FP32", "shape": [2, 1], "data": [0.75, -2.0] },
        ]})
    );

    let e = encode("safe", "abc", None, 2, &tensors(true));
    let len = e.header_len.unwrap();
    let v: Value = serde_json::from_slice(&e.body[..len]).unwrap();
    assert_eq!(
        v["outputs"][1],
        json!({ "name": "value", "datatype": "FP32", "shape": [2, 1],
        "parameters": { "binary_data_size": 8 } })
    );
    assert!(v.get("id").is_none(), "no id asked, none echoed");
    let tail: Vec<u8> = [0.75f32, -2.0]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    assert_eq!(&e.body[len..], tail.as_slice());
}
