//! The act decoder against hand-made bodies: shapes, encodings, field names.

use base64::Engine;

use super::*;

const CHW: [usize; 3] = [2, 2, 3];

fn decode(body: &str) -> Result<ActBody, ApiError> {
    decode_act(body.as_bytes(), CHW)
}

fn field(r: Result<ActBody, ApiError>) -> String {
    match r {
        Err(ApiError::Invalid { field, .. }) => field,
        other => panic!("expected a 422, got {other:?}"),
    }
}

#[test]
fn one_observation_and_a_batch_decode_in_order() {
    let one = "[[[0, 0.1, 0.2], [0.3, 0.4, 0.5]], [[0.6, 0.7, 0.8], [0.9, 1, 1.0]]]";
    let b = decode(&format!(r#"{{"observations": {one}, "seed": 3}}"#)).unwrap();
    assert_eq!((b.n, b.seed, b.obs.len()), (1, Some(3), 12));
    assert_eq!(b.obs[4], 0.4f32);
    let b = decode(&format!(
        r#"{{"mode": "greedy", "observations": [{one}, {one}]}}"#
    ))
    .unwrap();
    assert_eq!((b.n, b.mode, b.obs.len()), (2, ActionMode::Greedy, 24));
    assert_eq!(b.obs[12 + 11], 1.0);
}

/// Regression: a number before arrays at the same depth was accepted, and only a
/// `debug_assert` checked the total.
#[test]
fn ragged_mixed_and_misshaped_arrays_are_refused_naming_observations() {
    for bad in [
        "[0.5, [[0, 0, 0], [0, 0, 0]], [[0, 0, 0], [0, 0, 0]]]",
        "[[[0, 0, 0], [0, 0, 0]], [[0, 0, 0], [0, 0]]]",
        "[[[0, 0, 0], [0, 0, 0]], [[0, 0, 0], [0, 0, 0, 0]]]",
        "[[[0, 0, 0], [0, 0, 0]]]",
        "[[[[0, 0, 0], [0, 0, 0]], [[0, 0, 0], [0, 0, 0]]], 0.5]",
        "[[[0, 0, 0], [0, 0, 0]], [[0, 0, 0], [0, 0, [1]]]]",
        "[0, 0, 0]",
        "[]",
        "[[[0, 0, 0], [0, 0, 0]], [[0, 0, 0], [0, 0, 2]]]",
    ] {
        let r = decode(&format!(r#"{{"observations": {bad}}}"#));
        assert_eq!(field(r), "observations", "{bad}");
    }
}

#[test]
fn a_batch_over_the_maximum_is_refused_as_it_arrives() {
    let one = "[[[0,0,0],[0,0,0]],[[0,0,0],[0,0,0]]]";
    let many = vec![one; MAX_BATCH + 1].join(",");
    let r = decode(&format!(r#"{{"observations": [{many}]}}"#));
    assert_eq!(field(r), "observations");
    let ok = vec![one; MAX_BATCH].join(",");
    assert_eq!(
        decode(&format!(r#"{{"observations": [{ok}]}}"#)).unwrap().n,
        MAX_BATCH
    );
}

#[test]
fn encoded_observations_decode_whatever_the_field_order() {
    let b64 = base64::engine::general_purpose::STANDARD;
    let values: Vec<f32> = (0..24).map(|k| k as f32 / 24.0).collect();
    let data = b64.encode(
        values
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect::<Vec<u8>>(),
    );
    for body in [
        format!(
            r#"{{"observations": {{"encoding": "f32_base64", "shape": [2, 2, 2, 3], "data": "{data}"}}}}"#
        ),
        format!(
            r#"{{"observations": {{"data": "{data}", "shape": [2, 2, 2, 3], "encoding": "f32_base64"}}}}"#
        ),
    ] {
        let b = decode(&body).unwrap();
        assert_eq!((b.n, b.obs.clone()), (2, values.clone()));
    }
    let u8s = b64.encode([0u8, 51, 102, 153, 204, 255, 0, 0, 0, 0, 0, 255]);
    let b = decode(&format!(
        r#"{{"observations": {{"encoding": "u8_base64", "shape": [2, 2, 3], "data": "{u8s}"}}}}"#
    ))
    .unwrap();
    assert_eq!(b.obs[1], 0.2);
    assert_eq!(b.obs[11], 1.0);
}

#[test]
fn bad_encoded_observations_name_their_field() {
    let cases = [
        (
            r#"{"encoding": "f32_base64", "shape": [2, 2, 3], "data": "AAAAAA=="}"#,
            "observations.shape",
        ),
        (
            r#"{"encoding": "f32_base64", "shape": [18446744073709551615, 2, 2, 3], "data": ""}"#,
            "observations.shape",
        ),
        (
            r#"{"encoding": "f32_base64", "shape": [4611686018427387904, 4611686018427387904, 2], "data": ""}"#,
            "observations.shape",
        ),
        (
            r#"{"encoding": "f32_base64", "shape": [2, 2, 3], "data": "!!!!"}"#,
            "observations.data",
        ),
        (
            r#"{"encoding": "f16", "shape": [2, 2, 3], "data": ""}"#,
            "observations.encoding",
        ),
        (
            r#"{"shape": [2, 2, 3], "data": ""}"#,
            "observations.encoding",
        ),
        (
            r#"{"encoding": "u8_base64", "shape": [2, 2, 3], "data": "", "x": 1}"#,
            "observations.x",
        ),
    ];
    for (obs, want) in cases {
        let r = decode(&format!(r#"{{"observations": {obs}}}"#));
        assert_eq!(field(r), want, "{obs}");
    }
    // NaN as f32 bits is outside [0, 1].
    let b64 = base64::engine::general_purpose::STANDARD;
    let nan = b64.encode(f32::NAN.to_le_bytes().repeat(12));
    let r = decode(&format!(
        r#"{{"observations": {{"encoding": "f32_base64", "shape": [2, 2, 3], "data": "{nan}"}}}}"#
    ));
    assert_eq!(field(r), "observations.data");
}

#[test]
fn other_fields_are_checked_and_broken_json_is_a_400() {
    let one = "[[[0,0,0],[0,0,0]],[[0,0,0],[0,0,0]]]";
    assert_eq!(
        field(decode(&format!(
            r#"{{"observations": {one}, "mode": "best"}}"#
        ))),
        "mode"
    );
    assert_eq!(
        field(decode(&format!(r#"{{"observations": {one}, "seed": -1}}"#))),
        "seed"
    );
    assert_eq!(
        field(decode(&format!(r#"{{"observations": {one}, "x": 1}}"#))),
        "x"
    );
    assert_eq!(field(decode(r#"{"mode": "greedy"}"#)), "observations");
    assert!(matches!(
        decode(r#"{"observations": [[[0"#),
        Err(ApiError::Body(_))
    ));
}

#[test]
fn the_body_limit_covers_a_full_batch_in_every_encoding() {
    let chw = [4, 64, 64];
    let limit = body_limit(chw).unwrap();
    let per = 4 * 64 * 64;
    assert!(limit >= MAX_BATCH * per * 21);
    assert!(limit >= MAX_BATCH * per * 4 * 4 / 3 + 200);
    assert_eq!(body_limit([usize::MAX, 2, 1]), None);
}
