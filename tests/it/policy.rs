//! The model contract and inference through tract, checked against the plain reference forward
//! pass (an independent implementation) on models built in the test.

use cptrl::policy::build::HeadStyle;
use cptrl::policy::contract::{DEFAULT_MAX_BYTES, META_SCENARIO, ModelFile, set_meta};
use cptrl::policy::{EngineKind, Lineage, Policy, PolicyError};
use cptrl::risk::Objective;
use proptest::prelude::*;
use prost::Message;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tract_onnx::pb;

use crate::fixtures::{Naming, tiny_model, tiny_proto, tiny_scenario, tiny_weights};

fn random_obs(n: usize, seed: u64) -> Vec<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n * 4 * 32 * 32).map(|_| rng.random::<f32>()).collect()
}

fn close(a: &[f32], b: &[f32], tol: f32) -> bool {
    a.len() == b.len()
        && a.iter()
            .zip(b)
            .all(|(x, y)| (x - y).abs() <= tol * (1.0 + y.abs()))
}

/// The engines this machine runs: tract and direct always, onnxruntime where its library
/// loads. `CPTRL_REQUIRE_ORT` (set by `.ci/run`) makes a missing onnxruntime a failure.
fn engines() -> Vec<EngineKind> {
    let mut kinds = vec![EngineKind::Tract, EngineKind::Direct];
    match cptrl::policy::ort_engine::environment() {
        Ok(_) => kinds.push(EngineKind::Ort),
        Err(e) if std::env::var_os("CPTRL_REQUIRE_ORT").is_some() => {
            panic!("CPTRL_REQUIRE_ORT is set and {e}")
        }
        Err(e) => eprintln!("onnxruntime not tested: {e}"),
    }
    kinds
}

#[test]
fn every_engine_agrees_with_the_reference_forward_pass_in_every_export_style() {
    let weights = tiny_weights(3);
    let obs = random_obs(5, 1);
    for kind in engines() {
        for naming in [Naming::Cptrl, Naming::PyTorch] {
            for head in [HeadStyle::Gemm, HeadStyle::MatMulAdd] {
                let bytes = tiny_model(3, naming, head);
                let policy = Policy::from_bytes_with(&bytes, kind).unwrap();
                assert_eq!(policy.engine.name(), kind.name());
                let out = policy.engine.run(&obs, 5).unwrap();
                for k in 0..5 {
                    let (logits, value, features) = weights.forward(&obs[k * 4096..(k + 1) * 4096]);
                    let at = format!("{kind:?} {naming:?} {head:?}");
                    assert!(
                        close(&out.logits[k * 33..(k + 1) * 33], &logits, 1e-4),
                        "{at}"
                    );
                    assert!((out.value[k] - value).abs() < 1e-4, "{at}");
                    assert!(
                        close(&out.features[k * 32..(k + 1) * 32], &features, 1e-4),
                        "{at}"
                    );
                }
                // The head applied outside the graph gives the graph's logits.
                assert!(
                    close(&policy.head.logits(&out.features), &out.logits, 1e-5),
                    "{kind:?} {naming:?} {head:?} head"
                );
            }
        }
    }
}

/// The paper's network with random weights, as bytes.
fn paper_model(seed: u64) -> Vec<u8> {
    use cptrl::policy::build::{CnnSpec, CnnWeights, to_onnx};
    use cptrl::policy::contract::standard_metadata;
    to_onnx(
        &CnnWeights::random(&CnnSpec::paper(), seed),
        HeadStyle::Gemm,
        &standard_metadata(&cptrl::sim::ScenarioConfig::default(), &Lineage::default()).unwrap(),
    )
    .encode_to_vec()
}

/// An observation's outputs from the direct engine are the same bits whatever batch it comes
/// in and wherever in it: the evaluation chunks of different workers then give the same
/// episodes. Batch 1 splits the convolutions over threads, larger batches do not, so this also
/// holds the two paths to each other. (tract is batch-invariant too: it runs one plan per
/// observation.)
#[test]
fn the_direct_engine_gives_an_observation_the_same_bits_in_any_batch() {
    let bits = |v: &[f32]| v.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
    for (bytes, len) in [
        (
            tiny_model(5, Naming::PyTorch, HeadStyle::MatMulAdd),
            4 * 32 * 32,
        ),
        (paper_model(5), 4 * 126 * 126),
    ] {
        let policy = Policy::from_bytes_with(&bytes, EngineKind::Direct).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let obs: Vec<f32> = (0..19 * len).map(|_| rng.random::<f32>()).collect();
        let one: Vec<_> = (0..19)
            .map(|i| policy.engine.run(&obs[i * len..(i + 1) * len], 1).unwrap())
            .collect();
        for (start, n) in [(0, 19), (3, 2), (7, 9), (18, 1)] {
            let out = policy
                .engine
                .run(&obs[start * len..(start + n) * len], n)
                .unwrap();
            let (a, f) = (one[0].logits.len(), one[0].features.len());
            for (k, single) in one[start..start + n].iter().enumerate() {
                assert_eq!(bits(&out.logits[k * a..(k + 1) * a]), bits(&single.logits));
                assert_eq!(out.value[k].to_bits(), single.value[0].to_bits());
                assert_eq!(
                    bits(&out.features[k * f..(k + 1) * f]),
                    bits(&single.features)
                );
            }
        }
    }
}

/// The paper network on every engine, against tract at batch 1 and 64 to 1e-4.
#[test]
fn every_engine_agrees_with_tract_on_the_paper_network() {
    let bytes = paper_model(21);
    let tract = Policy::from_bytes_with(&bytes, EngineKind::Tract).unwrap();
    let len = 4 * 126 * 126;
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let obs: Vec<f32> = (0..64 * len).map(|_| rng.random::<f32>()).collect();
    let want = tract.engine.run(&obs, 64).unwrap();
    for kind in engines() {
        let policy = Policy::from_bytes_with(&bytes, kind).unwrap();
        assert!(
            cptrl::policy::outputs_agree(&policy.engine.run(&obs, 64).unwrap(), &want),
            "{kind:?} at batch 64"
        );
        let first = policy.engine.run(&obs[..len], 1).unwrap();
        assert!(
            close(&first.logits, &want.logits[..33], 1e-4),
            "{kind:?} at batch 1"
        );
    }
}

/// A graph outside the direct engine's family (here, an input scaling before the first
/// convolution) is refused by it with the reason, and `auto` runs it on another engine.
#[test]
fn a_graph_outside_the_direct_family_runs_on_another_engine() {
    let mut proto = tiny_proto(4);
    let g = graph(&mut proto);
    g.initializer.push(pb::TensorProto {
        name: "scale".into(),
        dims: vec![1],
        data_type: pb::tensor_proto::DataType::Float as i32,
        float_data: vec![1.0],
        ..Default::default()
    });
    g.node[0].input[0] = "scaled".into();
    g.node.insert(
        0,
        pb::NodeProto {
            name: "scale_obs".into(),
            op_type: "Mul".into(),
            input: vec!["obs".into(), "scale".into()],
            output: vec!["scaled".into()],
            ..Default::default()
        },
    );
    let bytes = proto.encode_to_vec();
    let err = Policy::from_bytes_with(&bytes, EngineKind::Direct)
        .err()
        .unwrap();
    assert!(err.to_string().contains("op Mul"), "{err}");
    let auto = Policy::from_bytes_with(&bytes, EngineKind::Auto).unwrap();
    assert_ne!(auto.engine.name(), "direct");
    let obs = random_obs(2, 6);
    let reference = Policy::from_bytes_with(&bytes, EngineKind::Tract).unwrap();
    assert!(cptrl::policy::outputs_agree(
        &auto.engine.run(&obs, 2).unwrap(),
        &reference.engine.run(&obs, 2).unwrap()
    ));
}

#[test]
fn the_contract_reads_shapes_head_and_scenario() {
    let f = ModelFile::parse(
        &tiny_model(1, Naming::PyTorch, HeadStyle::Gemm),
        DEFAULT_MAX_BYTES,
    )
    .unwrap();
    assert_eq!(
        (
            f.frames(),
            f.height_px(),
            f.width_px(),
            f.actions(),
            f.features()
        ),
        (4, 32, 32, 33, 32)
    );
    assert!(f.head().transposed && f.head().weight.starts_with("onnx::Gemm"));
    assert!(f.scenario_from_metadata());
    assert_eq!(f.scenario(), &tiny_scenario());
    assert_eq!(f.sha256().len(), 64);
    let (w, b) = f.head_params().unwrap();
    assert_eq!(w, tiny_weights(1).policy.0.data);
    assert_eq!(b, tiny_weights(1).policy.1.data);
    let f = ModelFile::parse(
        &tiny_model(1, Naming::Cptrl, HeadStyle::MatMulAdd),
        DEFAULT_MAX_BYTES,
    )
    .unwrap();
    assert!(!f.head().transposed);
    assert_eq!(
        f.head_params().unwrap().0,
        tiny_weights(1).policy.0.data,
        "read back in [A, F] order"
    );
}

#[test]
fn a_new_head_round_trips_through_the_file() {
    for head in [HeadStyle::Gemm, HeadStyle::MatMulAdd] {
        let parent = Policy::from_bytes(&tiny_model(2, Naming::Cptrl, head)).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let w: Vec<f32> = (0..33 * 32).map(|_| rng.random_range(-1.0..1.0)).collect();
        let b: Vec<f32> = (0..33).map(|_| rng.random_range(-1.0..1.0)).collect();
        let lineage = Lineage {
            parent_sha256: Some(parent.file.sha256().to_string()),
            objective: Some(Objective::paper_cpt()),
            stage: "stage2".into(),
            settings: None,
        };
        let bytes = parent.file.with_head(&w, &b, &lineage).unwrap();
        let child = Policy::from_bytes(&bytes).unwrap();
        assert_eq!(child.file.head_params().unwrap(), (w.clone(), b.clone()));
        assert_eq!(child.file.lineage(), &lineage);
        let obs = random_obs(3, 9);
        let out = child.engine.run(&obs, 3).unwrap();
        assert!(close(&child.head.logits(&out.features), &out.logits, 1e-5));
        // Only the head changed: the features are the parent's.
        assert_eq!(out.features, parent.engine.run(&obs, 3).unwrap().features);
    }
}

#[track_caller]
fn refused(proto: &pb::ModelProto) -> String {
    match ModelFile::parse(&proto.encode_to_vec(), DEFAULT_MAX_BYTES) {
        Err(e) => e.to_string(),
        Ok(_) => panic!("accepted a broken model"),
    }
}

fn graph(p: &mut pb::ModelProto) -> &mut pb::GraphProto {
    p.graph.as_mut().unwrap()
}

#[test]
fn non_conforming_files_are_refused_with_the_reason() {
    assert!(
        ModelFile::parse(b"definitely not protobuf \xff\xff", DEFAULT_MAX_BYTES)
            .unwrap_err()
            .to_string()
            .contains("not an ONNX model")
    );
    let bytes = tiny_model(1, Naming::Cptrl, HeadStyle::Gemm);
    assert!(matches!(
        ModelFile::parse(&bytes, 1000),
        Err(PolicyError::TooLarge { limit: 1000, .. })
    ));

    let mut p = tiny_proto(1);
    graph(&mut p).output.retain(|o| o.name != "value");
    assert!(refused(&p).contains("missing output \"value\""));

    let mut p = tiny_proto(1);
    graph(&mut p).input[0] = cptrl::policy::build::value_info("obs", &[4, 32, 32]);
    if let Some(pb::type_proto::Value::TensorType(t)) = graph(&mut p).input[0]
        .r#type
        .as_mut()
        .unwrap()
        .value
        .as_mut()
    {
        t.shape.as_mut().unwrap().dim[0].value =
            Some(pb::tensor_shape_proto::dimension::Value::DimValue(1));
    }
    assert!(refused(&p).contains("fixed batch size"));

    let mut p = tiny_proto(1);
    graph(&mut p).node[1].op_type = "Softplus".into();
    assert!(refused(&p).contains("unsupported op \"Softplus\""));

    let mut p = tiny_proto(1);
    let head = graph(&mut p)
        .node
        .iter_mut()
        .find(|n| n.output[0] == "logits")
        .unwrap();
    head.op_type = "Relu".into();
    head.input.truncate(1);
    assert!(refused(&p).contains("must be Gemm or MatMul+Add"));

    let mut p = tiny_proto(1);
    set_meta(
        &mut p,
        META_SCENARIO,
        r#"{"observation": {"width_px": 64, "height_px": 64}}"#.into(),
    );
    assert!(refused(&p).contains("64x64"));

    let mut p = tiny_proto(1);
    let scenario = serde_json::json!({"observation": {"width_px": 32, "height_px": 32}, "actions": {"headings": 4}});
    set_meta(&mut p, META_SCENARIO, scenario.to_string());
    assert!(
        refused(&p).contains("17"),
        "33 logits against a 17-action set"
    );

    let mut p = tiny_proto(1);
    let w = graph(&mut p)
        .initializer
        .iter_mut()
        .find(|t| t.name == "head.weight")
        .unwrap();
    w.raw_data.truncate(100);
    assert!(refused(&p).contains("head.weight"));
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    /// Corrupted bytes are refused or loaded, never a panic.
    #[test]
    fn hostile_bytes_never_panic(flips in proptest::collection::vec((0usize..200_000, any::<u8>()), 1..20), cut in 0usize..200_000) {
        let mut bytes = tiny_model(5, Naming::Cptrl, HeadStyle::Gemm);
        for (at, v) in flips {
            let n = bytes.len();
            bytes[at % n] ^= v;
        }
        bytes.truncate(cut.max(1));
        let _ = Policy::from_bytes(&bytes);
    }
}

/// Every engine agrees with tract to 1e-4 on the shipped models, on the observations their
/// own scenario renders and on random ones.
#[test]
fn every_engine_agrees_with_tract_on_the_shipped_models() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models");
    for name in ["stage1-cpu.onnx", "stage2-cpu-CPT.onnx"] {
        let bytes = std::fs::read(dir.join(name)).unwrap();
        let tract = Policy::from_bytes_with(&bytes, EngineKind::Tract).unwrap();
        let len: usize = tract.file.describe().observation.iter().product();
        let mut obs = vec![0.0f32; 16 * len];
        let scenario = std::sync::Arc::new(tract.file.scenario().clone());
        let mut envs = cptrl::sim::EnvBatch::new(scenario, 8, false).unwrap();
        let seeds: Vec<u64> = (0..8).collect();
        let rendered = cptrl::sim::ObsBuf::F32(&mut obs[..8 * len]);
        envs.reset(&seeds, None, rendered).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        obs[8 * len..].iter_mut().for_each(|v| *v = rng.random());
        let want = tract.engine.run(&obs, 16).unwrap();
        for kind in engines() {
            let policy = Policy::from_bytes_with(&bytes, kind).unwrap();
            let got = policy.engine.run(&obs, 16).unwrap();
            assert!(
                cptrl::policy::outputs_agree(&got, &want),
                "{kind:?} on {name}"
            );
        }
    }
}

/// The models shipped in `models/` load under the contract, each Stage 2 model names the
/// shipped Stage 1 file (by its SHA-256) as its parent, and all four were made with the settings
/// docs/RESULTS.md says: the `cpu` preset's Stage 1 and the 1,500-update warm-started Stage 2
/// (`configs/reproduce-cpu-lr-warm-1500.json`, one of its seeds).
#[test]
fn the_shipped_models_meet_the_contract_and_their_lineage_holds() {
    let preset: cptrl::experiment::ReproduceConfig = serde_json::from_str(include_str!(
        "../../configs/reproduce-cpu-lr-warm-1500.json"
    ))
    .unwrap();
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models");
    let load = |name: &str| {
        cptrl::policy::Policy::load(&dir.join(name), Default::default())
            .unwrap_or_else(|e| panic!("{name}: {e}"))
    };
    let stage1 = load("stage1-cpu.onnx");
    assert_eq!(stage1.file.lineage().stage, "stage1");
    assert_eq!(
        stage1.file.lineage().settings,
        Some(serde_json::to_value(&preset.stage1).unwrap())
    );
    for (label, objective) in ["AVG", "CPT", "CVaR_0.25"]
        .into_iter()
        .zip(&preset.objectives)
    {
        let child = load(&format!("stage2-cpu-{label}.onnx"));
        assert_eq!(child.file.lineage().stage, "stage2");
        assert_eq!(
            child.file.lineage().parent_sha256.as_deref(),
            Some(stage1.file.sha256())
        );
        assert_eq!(child.file.lineage().objective.unwrap().label(), label);
        assert_eq!(child.file.scenario(), stage1.file.scenario());
        // Read back as a config, so settings added since (with their defaults) compare equal;
        // the run's init and seed are the child's own, from among the preset's.
        let recorded: cptrl::train::stage2::Stage2Config =
            serde_json::from_value(child.file.lineage().settings.clone().unwrap()).unwrap();
        let inits = if preset.inits.is_empty() {
            vec![preset.stage2.init]
        } else {
            preset.inits.clone()
        };
        assert!(
            inits.contains(&recorded.init),
            "{label}: init {:?}",
            recorded.init
        );
        assert!(
            preset.stage2_seeds().contains(&recorded.seed),
            "{label}: seed {}",
            recorded.seed
        );
        let settings = cptrl::train::stage2::Stage2Config {
            objective: *objective,
            init: recorded.init,
            seed: recorded.seed,
            ..preset.stage2.clone()
        };
        assert_eq!(recorded, settings, "{label}");
    }
}

/// `cptrl policy inspect FILE`: whether it succeeded, and its stderr.
fn inspect(path: &std::path::Path) -> (bool, String) {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_cptrl"))
        .args(["policy", "inspect"])
        .arg(path)
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// A 3-channel declaration (input and scenario metadata agreeing) before the 4-channel
/// convolution of `tiny_proto`: every static check passes.
fn lying_about_its_input() -> Vec<u8> {
    let mut p = tiny_proto(1);
    graph(&mut p).input[0] = cptrl::policy::build::value_info("obs", &[3, 32, 32]);
    let scenario =
        serde_json::json!({"observation": {"width_px": 32, "height_px": 32, "frames": 3}});
    set_meta(&mut p, META_SCENARIO, scenario.to_string());
    p.encode_to_vec()
}

/// Regression: `policy inspect` called a model valid whose declared input `[3, 32, 32]`
/// contradicts its first convolution's 4-channel weights; only `evaluate` found out.
#[test]
fn a_model_whose_input_contradicts_its_weights_is_refused_on_load_upload_and_inspect() {
    let bytes = lying_about_its_input();
    // tract refuses it while optimising the graph; an engine that builds it anyway fails the
    // zero-observation run that ends validation.
    let refusal = |m: &str| {
        m.contains("Impossible to unify") || m.contains("does not run on its declared input")
    };
    let e = Policy::from_bytes(&bytes).err().expect("refused");
    assert!(refusal(&e.to_string()), "{e}");

    let dir = crate::service::scratch("policy-lying");
    let path = dir.join("lying.onnx");
    std::fs::write(&path, &bytes).unwrap();
    let (ok, stderr) = inspect(&path);
    assert!(!ok && refusal(&stderr), "{stderr}");

    let app = crate::service::App::start(&dir);
    let auth = format!("Bearer {}", crate::service::TOKEN);
    let r = crate::service::request(
        app.addr,
        "POST",
        "/v1/policies?name=lying",
        &[
            ("Authorization", &auth),
            ("Content-Type", "application/octet-stream"),
        ],
        &bytes,
    );
    assert_eq!(r.status, 422, "{}", r.text());
    assert_eq!(r.json()["field"], "onnx");
}

/// Regression: the size limit was checked after reading the whole file (a 2 GiB file cost
/// 2.1 GB first). A sparse 1 TiB file is refused at once: reading it would not finish.
#[test]
fn a_model_file_over_the_limit_is_refused_before_it_is_read() {
    let dir = crate::service::scratch("policy-huge");
    let path = dir.join("huge.onnx");
    std::fs::File::create(&path)
        .unwrap()
        .set_len(1 << 40)
        .unwrap();
    assert!(matches!(
        cptrl::policy::read_model_file(&path),
        Err(PolicyError::TooLarge {
            limit: DEFAULT_MAX_BYTES,
            ..
        })
    ));
    let (ok, stderr) = inspect(&path);
    assert!(!ok && stderr.contains("over the"), "{stderr}");
}

/// Regression: `dims.iter().product()` on declared initializer shapes could overflow.
#[test]
fn initializer_shapes_that_overflow_or_go_negative_are_refused() {
    for dims in [vec![i64::MAX, 4], vec![-1, 33], vec![1 << 32, 1 << 32]] {
        let mut p = tiny_proto(1);
        let init = graph(&mut p)
            .initializer
            .iter_mut()
            .find(|t| t.dims.len() == 2)
            .unwrap();
        init.dims = dims.clone();
        let bytes = p.encode_to_vec();
        let r =
            std::panic::catch_unwind(|| Policy::from_bytes(&bytes).err().map(|e| e.to_string()));
        let msg = r
            .unwrap_or_else(|_| panic!("dims {dims:?} panicked"))
            .expect("refused");
        assert!(!msg.is_empty(), "{dims:?}");
    }
}
