//! The act decoder against hand-made bodies: shapes, encodings, field names.

use base64::Engine;

use super::*;

const CHW: [usize; 3] = [2, 2, 3];

/// Decodes `body` from memory, checking that the streamed decoder (a second parser over the
/// same grammar: serde_json's reader) gives the same observations or refuses the same field.
fn decode(body: &str) -> Result<ActBody, ApiError> {
    let whole = decode_act_slice(body.as_bytes(), CHW);
    let streamed = decode_act(body.as_bytes(), CHW);
    match (&whole, &streamed) {
        (Ok(a), Ok(b)) => assert_eq!((&a.obs, a.n, a.seed), (&b.obs, b.n, b.seed), "{body}"),
        // The same field refused (serde_json's two readers may place a column differently).
        (Err(a), Err(b)) => assert_eq!(refused(a), refused(b), "{body}"),
        _ => panic!("the paths disagree on {body}: {whole:?} against {streamed:?}"),
    }
    whole
}

fn refused(e: &ApiError) -> String {
    match e {
        ApiError::Invalid { field, .. } => field.clone(),
        other => format!("{:?}", std::mem::discriminant(other)),
    }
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

/// Base64 decoded into the values' own memory: either encoding in either field order gives the
/// values a scalar decoder gives (the `base64` crate, a second implementation), over several of
/// the u8 path's 4,096-character chunks and with JSON's escaped `\/`; broken data is refused
/// naming `observations.data`.
#[test]
fn long_base64_decodes_as_a_scalar_decoder_does_and_broken_data_names_its_field() {
    let b64 = base64::engine::general_purpose::STANDARD;
    let chw = [3, 50, 70];
    let per = 3 * 50 * 70;
    let pixels: Vec<u8> = (0..per).map(|i| (i * 89 % 256) as u8).collect();
    let floats: Vec<f32> = (0..per).map(|i| (i * 7 % 1000) as f32 / 999.0).collect();
    let f32_bytes: Vec<u8> = floats.iter().flat_map(|v| v.to_le_bytes()).collect();
    let body = |encoding: &str, data: &str, data_first: bool| {
        let shape = "[3, 50, 70]";
        if data_first {
            format!(
                r#"{{"observations": {{"data": "{data}", "shape": {shape}, "encoding": "{encoding}"}}}}"#
            )
        } else {
            format!(
                r#"{{"observations": {{"encoding": "{encoding}", "shape": {shape}, "data": "{data}"}}}}"#
            )
        }
    };
    let both = |text: &str| {
        let whole = decode_act_slice(text.as_bytes(), chw);
        let streamed = decode_act(text.as_bytes(), chw);
        match (whole, streamed) {
            (Ok(a), Ok(b)) => {
                assert_eq!(a.obs, b.obs);
                Ok(a.obs)
            }
            (Err(a), Err(b)) => {
                assert_eq!(refused(&a), refused(&b));
                Err(refused(&a))
            }
            (a, b) => panic!("the paths disagree: {a:?} against {b:?}"),
        }
    };
    let u8_data = b64.encode(&pixels);
    let f32_data = b64.encode(&f32_bytes);
    assert!(u8_data.contains('/') && u8_data.len() > 3 * 4096);
    let scaled: Vec<f32> = pixels.iter().map(|&b| f32::from(b) / 255.0).collect();
    for data_first in [false, true] {
        for escaped in [false, true] {
            let esc = |d: &str| {
                if escaped {
                    d.replace('/', "\\/")
                } else {
                    d.to_owned()
                }
            };
            let got = both(&body("u8_base64", &esc(&u8_data), data_first)).unwrap();
            assert_eq!(
                got, scaled,
                "u8, data first {data_first}, escaped {escaped}"
            );
            let got = both(&body("f32_base64", &esc(&f32_data), data_first)).unwrap();
            assert_eq!(
                got, floats,
                "f32, data first {data_first}, escaped {escaped}"
            );
        }
    }
    // Padding that ends the first 4,096-character chunk: each chunk alone is valid base64.
    let short_first = b64.encode(&pixels[..3070]) + &b64.encode(&pixels[3070..]);
    assert_eq!(b64.encode(&pixels[..3070]).len(), 4096);
    // Two bytes past a whole number of f32s.
    let ragged = b64.encode([&f32_bytes[..], &[0, 0]].concat());
    for data_first in [false, true] {
        for (encoding, data) in [
            ("u8_base64", short_first.as_str()),
            ("f32_base64", short_first.as_str()),
            ("f32_base64", ragged.as_str()),
            ("u8_base64", "AAAA\\u00e9AAA"),
        ] {
            let r = both(&body(encoding, data, data_first));
            assert_eq!(
                r,
                Err("observations.data".into()),
                "{encoding} {data_first}"
            );
        }
    }
    let not_a_string =
        r#"{"observations": {"encoding": "u8_base64", "shape": [3, 50, 70], "data": [1, 2]}}"#;
    assert_eq!(both(not_a_string), Err("observations.data".into()));
    // Bytes that are not UTF-8 inside the string: refused as base64, not a panic.
    let mut raw = body("u8_base64", &u8_data, false).into_bytes();
    let at = raw.len() - 10;
    raw[at] = 0xff;
    let r = decode_act_slice(&raw, chw);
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

#[test]
fn the_first_value_outside_the_unit_interval_is_found_in_any_block() {
    let mut v = vec![0.5f32; 200];
    v[0] = 0.0;
    v[199] = 1.0;
    v[100] = -0.0;
    assert_eq!(first_outside_unit(&v), None);
    for (at, bad) in [
        (0, -1e-7),
        (63, 1.0000001),
        (64, f32::NAN),
        (130, f32::INFINITY),
    ] {
        let mut w = v.clone();
        w[at] = bad;
        w[199] = 2.0;
        assert_eq!(first_outside_unit(&w), Some(at), "{bad} at {at}");
    }
    assert_eq!(first_outside_unit(&[]), None);
}

/// A body sent in many small chunks: a read-whole route and a streaming one (a `whole_max` the
/// body passes) decode the same batch; past `limit` both refuse it as too large.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_chunked_body_decodes_the_same_whole_or_streamed_and_is_capped_in_both() {
    let one = "[[[0,0.25,0.5],[0.75,1,0.125]],[[0,0,0],[1,1,1]]]";
    let text = format!(
        r#"{{"observations": [{}], "mode": "greedy"}}"#,
        vec![one; 40].join(", ")
    );
    let body = |text: &str| {
        let chunks: Vec<Result<Bytes, std::io::Error>> = text
            .as_bytes()
            .chunks(97)
            .map(|c| Ok(Bytes::copy_from_slice(c)))
            .collect();
        Body::from_stream(tokio_stream::iter(chunks))
    };
    let run = |whole_max: usize, limit: usize| {
        let b = body(&text);
        async move {
            decode_body(b, limit, whole_max, move |r| {
                let whole = matches!(r, Received::Whole(_));
                let act = match r {
                    Received::Whole(bytes) => decode_act_slice(&bytes, CHW),
                    Received::Streamed(mut reader) => decode_act(&mut reader, CHW),
                }?;
                Ok((whole, act))
            })
            .await
        }
    };
    let (whole, a) = run(1 << 20, 1 << 20).await.unwrap();
    let (streamed, b) = run(100, 1 << 20).await.unwrap();
    assert!(whole && !streamed);
    assert_eq!((a.n, a.mode), (40, ActionMode::Greedy));
    assert_eq!((&a.obs, a.n), (&b.obs, b.n));
    assert_eq!(a.obs[40 * 12 - 7], 0.125);
    for whole_max in [1 << 20, 100] {
        let r = run(whole_max, text.len() - 1).await;
        assert!(matches!(r, Err(ApiError::TooLarge)), "{whole_max}: {r:?}");
    }
}
