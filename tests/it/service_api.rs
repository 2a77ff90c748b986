//! The service end to end: uploads and aliases, the job queue (evaluate, Stage 2, cancel, resume
//! after a stop), evaluations and comparisons, live events, metrics, and acting on scenes. The
//! truths are an in-process evaluation of the same model and seeds, the simulator's own
//! renderer, and the bytes that were uploaded.

use std::sync::atomic::AtomicBool;
use std::time::Duration;

use base64::Engine;
use cptrl::eval::{EvalConfig, evaluate};
use cptrl::policy::build::HeadStyle;
use cptrl::policy::{ActionMode, Policy};
use cptrl::sim::{Env, EpisodeOutcome, PedCount, ScenarioConfig};
use serde_json::{Value, json};
use sha2::Digest;

use crate::fixtures::{Naming, tiny_model, tiny_scenario};
use crate::service::{App, TOKEN, request, scratch};

fn tiny_id() -> String {
    hex(&sha2::Sha256::digest(tiny_model(
        21,
        Naming::Cptrl,
        HeadStyle::Gemm,
    )))
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

fn eval_cfg(episodes: usize) -> EvalConfig {
    EvalConfig {
        episodes,
        peds: PedCount::Fixed(10),
        seed_base: 500,
        mode: ActionMode::Sample,
        max_envs: 8,
        ..EvalConfig::default()
    }
}

/// The outcomes an in-process evaluation of the tiny model gives.
fn reference_outcomes(cfg: &EvalConfig) -> Vec<EpisodeOutcome> {
    let policy = Policy::from_bytes(&tiny_model(21, Naming::Cptrl, HeadStyle::Gemm)).unwrap();
    let mut out = vec![];
    evaluate(&policy, cfg, &AtomicBool::new(false), |c| {
        out.extend_from_slice(c)
    })
    .unwrap();
    out
}

fn stored_outcomes(app: &App, evaluation: i64) -> Vec<EpisodeOutcome> {
    serde_json::from_value(
        app.get(&format!("/v1/evaluations/{evaluation}/episodes"))
            .json(),
    )
    .unwrap()
}

fn submit(app: &App, spec: Value) -> i64 {
    let r = app.send("POST", "/v1/jobs", &spec);
    assert_eq!(r.status, 202, "{}", r.text());
    r.json()["id"].as_i64().unwrap()
}

#[test]
fn uploads_are_validated_deduplicated_downloadable_and_deletable() {
    let app = App::start(&scratch("svc-upload"));
    let other = tiny_model(99, Naming::PyTorch, HeadStyle::MatMulAdd);
    let auth = format!("Bearer {TOKEN}");
    let up = |body: &[u8], auth: &str| {
        request(
            app.addr,
            "POST",
            "/v1/policies?name=other",
            &[
                ("Authorization", auth),
                ("Content-Type", "application/octet-stream"),
            ],
            body,
        )
    };
    assert_eq!(up(&other, "Bearer wrong").status, 401);
    let first = up(&other, &auth);
    assert_eq!(first.status, 201, "{}", first.text());
    let id = first.json()["id"].as_str().unwrap().to_owned();
    assert_eq!(id, hex(&sha2::Sha256::digest(&other)));
    assert_eq!(
        first.header("location"),
        Some(format!("/v1/policies/{id}").as_str())
    );
    assert_eq!(
        up(&other, &auth).status,
        200,
        "the same bytes are one policy"
    );
    let bad = up(b"not an onnx file", &auth);
    assert_eq!(bad.status, 422);
    assert_eq!(bad.json()["field"], "onnx");
    let page = app.get("/v1/policies?limit=1").json();
    assert_eq!(page["items"].as_array().unwrap().len(), 1);
    let rest = app
        .get(&format!("/v1/policies?after={}", page["next"]))
        .json();
    assert_eq!(rest["items"][0]["id"], id.as_str());
    assert!(rest["next"].is_null());
    assert_eq!(app.get("/v1/policies?limit=0").json()["field"], "limit");

    let down = app.get(&format!("/v1/policies/{id}/onnx"));
    assert_eq!(down.body, other, "the download is the uploaded file");

    // Aliases: act through one; moving it is a rollback; a policy with an alias is kept.
    let r = app.send("PUT", "/v1/aliases/production", &json!({ "policy": id }));
    assert_eq!(r.status, 200, "{}", r.text());
    assert_eq!(app.get("/v1/policies/production").json()["id"], id.as_str());
    assert_eq!(
        app.send("DELETE", &format!("/v1/policies/{id}"), &json!({}))
            .status,
        409
    );
    let r = app.send(
        "PUT",
        "/v1/aliases/production",
        &json!({ "policy": tiny_id() }),
    );
    assert_eq!(r.json()["policy_id"], tiny_id().as_str());
    assert_eq!(
        app.send("PUT", "/v1/aliases/Bad%20Name", &json!({ "policy": id }))
            .json()["field"],
        "name"
    );
    assert_eq!(
        app.send("DELETE", &format!("/v1/policies/{id}"), &json!({}))
            .status,
        204
    );
    assert_eq!(app.get(&format!("/v1/policies/{id}")).status, 404);
}

#[test]
fn a_policy_is_named_by_its_name_or_an_id_prefix_and_a_shared_one_is_refused() {
    let app = App::start(&scratch("svc-names"));
    let auth = format!("Bearer {TOKEN}");
    let upload = |seed: u64, name: &str| {
        let r = request(
            app.addr,
            "POST",
            &format!("/v1/policies?name={name}"),
            &[
                ("Authorization", &auth),
                ("Content-Type", "application/octet-stream"),
            ],
            &tiny_model(seed, Naming::Cptrl, HeadStyle::Gemm),
        );
        assert_eq!(r.status, 201, "{}", r.text());
        r.json()["id"].as_str().unwrap().to_owned()
    };
    let solo = upload(90, "solo");
    let (older, newer) = (upload(91, "twin"), upload(92, "twin"));

    assert_eq!(app.get("/v1/policies/solo").json()["id"], solo.as_str());
    assert_eq!(
        app.get(&format!("/v1/policies/{}", &solo[..8])).json()["id"],
        solo.as_str()
    );
    let prefix7 = app.get(&format!("/v1/policies/{}", &solo[..7]));
    assert_eq!(prefix7.status, 404, "{}", prefix7.text());
    assert!(
        prefix7.json()["detail"]
            .as_str()
            .unwrap()
            .contains("8 hex digits")
    );
    let listed = app.get("/v1/policies?name=twin").json();
    let ids: Vec<&str> = listed["items"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["id"].as_str().unwrap())
        .collect();
    assert_eq!(ids, [older.as_str(), newer.as_str()]);

    // A shared name names neither: the answer lists both, newest first.
    let shared = app.get("/v1/policies/twin");
    assert_eq!(shared.status, 409, "{}", shared.text());
    let detail = shared.json()["detail"].as_str().unwrap().to_owned();
    let (at_newer, at_older) = (detail.find(&newer[..12]), detail.find(&older[..12]));
    assert!(at_newer.is_some() && at_newer < at_older, "{detail}");
    for (path, body) in [
        ("/v1/aliases/production", json!({ "policy": "twin" })),
        (
            "/v1/jobs",
            json!({ "kind": "evaluate", "policy": "twin", "evaluation": { "episodes": 1 } }),
        ),
    ] {
        let r = app.send(
            if path.ends_with("jobs") {
                "POST"
            } else {
                "PUT"
            },
            path,
            &body,
        );
        assert_eq!(
            (r.status, r.json()["field"].as_str()),
            (422, Some("policy")),
            "{}",
            r.text()
        );
        assert!(
            r.json()["detail"]
                .as_str()
                .unwrap()
                .contains("is the name of 2 policies")
        );
    }

    // Names reach every route that takes a policy, and the answer says which matched.
    let r = app.send(
        "PUT",
        "/v1/aliases/production",
        &json!({ "policy": "solo" }),
    );
    assert_eq!(r.json()["policy_id"], solo.as_str());
    assert_eq!(
        app.get("/v1/aliases/production").json()["policy_id"],
        solo.as_str()
    );
    assert_eq!(app.get("/v1/aliases/staging").status, 404);
    let v2 = app.get(&format!("/v2/models/{}", &newer[..10])).json();
    assert_eq!(v2["versions"][0], newer.as_str());
    let job = submit(
        &app,
        json!({ "kind": "evaluate", "policy": &older[..9], "evaluation": { "episodes": 1 } }),
    );
    let job = app.wait_job(job, Duration::from_secs(120));
    assert_eq!(job["policy_id"], older.as_str());

    // A policy with evaluations is deleted (with them) only when the deletion says so.
    let evaluation = job["result"]["evaluation"].as_i64().unwrap();
    let delete = |query: &str| {
        app.send(
            "DELETE",
            &format!("/v1/policies/{older}{query}"),
            &json!({}),
        )
    };
    let kept = delete("");
    assert_eq!(kept.status, 409, "{}", kept.text());
    assert!(
        kept.json()["detail"]
            .as_str()
            .unwrap()
            .contains("1 evaluation(s) of 1 episodes")
    );
    assert_eq!(delete("?cascade=everything").json()["field"], "cascade");
    assert_eq!(
        app.get(&format!("/v1/evaluations/{evaluation}")).status,
        200
    );
    let by_prefix = app.send(
        "DELETE",
        &format!("/v1/policies/{}?cascade=evaluations", &older[..12]),
        &json!({}),
    );
    assert_eq!(by_prefix.status, 404, "a deletion takes the whole id");
    assert_eq!(delete("?cascade=evaluations").status, 204);
    assert_eq!(
        app.get(&format!("/v1/evaluations/{evaluation}")).status,
        404
    );
    assert_eq!(
        app.get("/v1/policies?name=twin").json()["items"][0]["id"],
        newer.as_str()
    );
}

#[test]
fn an_evaluation_job_stores_exactly_the_in_process_episodes() {
    let app = App::start(&scratch("svc-eval"));
    let cfg = eval_cfg(40);
    let spec = json!({ "kind": "evaluate", "policy": tiny_id(), "evaluation": cfg });
    let key = [
        ("Idempotency-Key", "eval-1"),
        ("Authorization", &format!("Bearer {TOKEN}")),
    ];
    let post = |spec: &Value| {
        let mut h = key.to_vec();
        h.push(("Content-Type", "application/json"));
        request(
            app.addr,
            "POST",
            "/v1/jobs",
            &h,
            spec.to_string().as_bytes(),
        )
    };
    let r = post(&spec);
    assert_eq!(r.status, 202, "{}", r.text());
    let id = r.json()["id"].as_i64().unwrap();
    let again = post(&spec);
    assert_eq!((again.status, again.json()["id"].as_i64()), (200, Some(id)));

    // Live events end with the finished job.
    let events = app.get(&format!("/v1/jobs/{id}/events")).text();
    assert!(events.contains("\"status\":\"succeeded\""), "{events}");
    let job = app.wait_job(id, Duration::from_secs(120));
    assert_eq!(job["status"], "succeeded", "{job}");
    assert_eq!(job["progress"], 1.0);
    let evaluation = job["result"]["evaluation"].as_i64().unwrap();

    let stored = stored_outcomes(&app, evaluation);
    assert_eq!(
        stored,
        reference_outcomes(&cfg),
        "bit for bit, in seed order"
    );
    let detail = app.get(&format!("/v1/evaluations/{evaluation}")).json();
    assert_eq!(detail["complete"], true);
    let mean = stored.iter().map(|e| e.reward).sum::<f64>() / 40.0;
    let served = detail["summary"]["rewards"]["mean"]["mean"]
        .as_f64()
        .unwrap();
    assert!((served - mean).abs() < 1e-12, "{served} vs {mean}");

    let h = app
        .get(&format!(
            "/v1/evaluations/{evaluation}/histogram?metric=velocity&bins=7"
        ))
        .json();
    let counted: u64 = h["counts"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c.as_u64().unwrap())
        .sum();
    assert_eq!((h["counts"].as_array().unwrap().len(), counted), (7, 40));
    assert_eq!(
        app.get(&format!("/v1/evaluations/{evaluation}/histogram?bins=0"))
            .json()["field"],
        "bins"
    );
    let csv = app
        .get(&format!("/v1/evaluations/{evaluation}/episodes?format=csv"))
        .text();
    assert_eq!(csv.lines().count(), 41);
    assert!(
        csv.lines()
            .nth(1)
            .unwrap()
            .starts_with(&format!("{},10,", stored[0].seed))
    );

    let replay = app
        .get(&format!(
            "/v1/evaluations/{evaluation}/episodes/3/trajectory?frames=true"
        ))
        .json();
    assert_eq!(replay["matches_stored"], true);
    // The replay's first frame is the one the simulator renders at that seed's reset.
    let mut env = Env::new(std::sync::Arc::new(tiny_scenario())).unwrap();
    env.reset(stored[3].seed).unwrap();
    let expected: Vec<u8> = env
        .newest_frame()
        .iter()
        .map(|v| (v * 255.0).round() as u8)
        .collect();
    let frames = replay["frames_u8_base64"].as_array().unwrap();
    assert_eq!(frames.len() as u32, stored[3].steps + 1);
    let first = base64::engine::general_purpose::STANDARD
        .decode(frames[0].as_str().unwrap())
        .unwrap();
    assert_eq!(first, expected);
    assert_eq!(
        replay["trajectory"]["steps"].as_array().unwrap().len() as u32,
        stored[3].steps + 1
    );

    // A second evaluation on the same seeds pairs with the first: identical policy, zero
    // difference.
    let second = submit(
        &app,
        json!({ "kind": "evaluate", "policy": tiny_id(), "evaluation": cfg }),
    );
    let e2 = app.wait_job(second, Duration::from_secs(120))["result"]["evaluation"]
        .as_i64()
        .unwrap();
    let cmp = app
        .get(&format!("/v1/compare?evaluations={evaluation},{e2}"))
        .json();
    assert_eq!(cmp["same_seeds"], true);
    assert_eq!(cmp["items"][1]["paired_vs_first"]["mean"]["mean"], 0.0);
    assert_eq!(
        cmp["items"][0]["reward_histogram"]["edges"],
        cmp["items"][1]["reward_histogram"]["edges"]
    );
    assert_eq!(cmp["notes"], json!([]));

    // Ten episodes on the first ten of those seeds with 11 pedestrians: paired on the ten shared
    // seeds (the mean difference computed here from the stored episodes), and both facts said.
    let few = EvalConfig {
        episodes: 10,
        peds: PedCount::Fixed(11),
        ..cfg.clone()
    };
    let third = submit(
        &app,
        json!({ "kind": "evaluate", "policy": tiny_id(), "evaluation": few }),
    );
    let e3 = app.wait_job(third, Duration::from_secs(120))["result"]["evaluation"]
        .as_i64()
        .unwrap();
    let cmp = app
        .get(&format!("/v1/compare?evaluations={evaluation},{e3}"))
        .json();
    assert_eq!(
        (
            cmp["same_seeds"].as_bool(),
            cmp["items"][1]["shared_seeds"].as_u64()
        ),
        (Some(false), Some(10))
    );
    let crowded = stored_outcomes(&app, e3);
    let by_hand = crowded
        .iter()
        .zip(&stored)
        .map(|(c, s)| {
            assert_eq!(c.seed, s.seed);
            c.reward - s.reward
        })
        .sum::<f64>()
        / 10.0;
    let paired = cmp["items"][1]["paired_vs_first"]["mean"]["mean"]
        .as_f64()
        .unwrap();
    assert!(
        (paired - by_hand).abs() < 1e-12,
        "{paired} against {by_hand}"
    );
    let notes: Vec<&str> = cmp["notes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|n| n.as_str().unwrap())
        .collect();
    assert!(
        notes[0].contains("shares 10 of its 10 seeds")
            && notes[0].contains("paired on those 10 alone"),
        "{notes:?}"
    );
    assert!(notes[1].contains("peds 11 against 10"), "{notes:?}");

    // What a job would cost, before it is queued: the spec as it would run, its episodes (by
    // hand: 100 updates × 2·4·32 SPSA episodes, 5 validations of 256, 500 test episodes) and
    // an ETA at the pace the evaluations above ran. Nothing is queued.
    let queued_before = app.get("/v1/jobs?limit=200").json()["items"]
        .as_array()
        .unwrap()
        .len();
    let est = |stage2: Value| {
        let r = request(app.addr, "POST", "/v1/jobs/estimate", &[("Content-Type", "application/json")],
            json!({ "kind": "stage2", "policy": &tiny_id()[..8], "stage2": stage2, "evaluation": { "episodes": 500 } }).to_string().as_bytes());
        (r.status, r.json())
    };
    let (status, e) = est(json!({ "updates": 100 }));
    assert_eq!(status, 200, "{e}");
    assert_eq!(
        (
            e["budget"]["training_episodes"].as_u64(),
            e["budget"]["evaluation_episodes"].as_u64()
        ),
        (Some(25_600 + 5 * 256), Some(500))
    );
    assert_eq!(e["spec"]["policy"], tiny_id().as_str());
    assert_eq!(e["spec"]["stage2"]["spsa"]["perturbations"], 4);
    let rate = e["rate_eps"].as_f64().unwrap();
    assert!(
        (e["eta_s"].as_f64().unwrap() - 27_380.0 / rate).abs() < 1e-6 * 27_380.0 / rate,
        "{e}"
    );
    assert!(
        e["warnings"][0]
            .as_str()
            .unwrap()
            .contains("re-initialised"),
        "{e}"
    );
    let (_, warm) = est(json!({ "updates": 100, "init": "stage1" }));
    assert_eq!(warm["warnings"], json!([]));
    let (status, bad) = est(json!({ "spsa": { "episodes": 0 } }));
    assert_eq!(
        (status, bad["field"].as_str()),
        (422, Some("stage2.spsa.episodes")),
        "{bad}"
    );
    assert_eq!(
        app.get("/v1/jobs?limit=200").json()["items"]
            .as_array()
            .unwrap()
            .len(),
        queued_before
    );

    // The evaluations list pages as every list does, newest first.
    let first_page = app.get("/v1/evaluations?limit=2").json();
    let ids = |page: &Value| -> Vec<i64> {
        page["items"]
            .as_array()
            .unwrap()
            .iter()
            .map(|e| e["id"].as_i64().unwrap())
            .collect()
    };
    assert_eq!(
        (ids(&first_page), first_page["next"].as_i64()),
        (vec![e3, e2], Some(e2))
    );
    let rest = app
        .get(&format!("/v1/evaluations?limit=2&before={e2}"))
        .json();
    assert_eq!(
        (ids(&rest), rest["next"].as_i64()),
        (vec![evaluation], None)
    );

    let metrics = app.get("/metrics").text();
    assert!(
        metrics.contains("cptrl_episodes_simulated_total 90"),
        "{metrics}"
    );
    assert!(metrics.contains("route=\"/v1/jobs/{id}\""), "{metrics}");
}

#[test]
fn a_stage2_job_stores_a_child_policy_and_evaluates_it() {
    let app = App::start(&scratch("svc-stage2"));
    let spec = json!({
        "kind": "stage2",
        "policy": tiny_id(),
        "stage2": {
            "objective": { "measure": "cvar", "alpha": 0.25 },
            "updates": 2,
            "spsa": { "perturbations": 1, "episodes": 4 },
            "max_envs": 8
        },
        "evaluation": eval_cfg(8)
    });
    let id = submit(&app, spec);
    let job = app.wait_job(id, Duration::from_secs(300));
    assert_eq!(job["status"], "succeeded", "{job}");
    assert_eq!(job["result"]["curve"].as_array().unwrap().len(), 2);
    let child = job["result"]["policy"].as_str().unwrap();
    let p = app.get(&format!("/v1/policies/{child}")).json();
    assert_eq!(p["parent_id"], tiny_id().as_str());
    assert_eq!(p["objective"], "CVaR_0.25");
    assert_eq!(p["job_id"], id);
    let children = app
        .get(&format!("/v1/policies?parent={}", tiny_id()))
        .json();
    assert_eq!(children["items"][0]["id"], child);
    let evaluation = job["result"]["evaluation"].as_i64().unwrap();
    assert_eq!(stored_outcomes(&app, evaluation).len(), 8);
}

/// A Stage 2 learning curve without its wall times (the only part that differs between runs).
pub fn without_wall_times(curve: &Value) -> Value {
    let mut c = curve.clone();
    for point in c.as_array_mut().unwrap() {
        point.as_object_mut().unwrap().remove("wall_s");
    }
    c
}

/// A Stage 2 job that has kept `updates` checkpointed updates.
fn stage2_spec(updates: u64) -> Value {
    json!({
        "kind": "stage2",
        "policy": tiny_id(),
        "stage2": {
            "objective": { "measure": "cpt" },
            "updates": updates,
            "checkpoint_every": 1,
            "spsa": { "perturbations": 1, "episodes": 8 },
            "max_envs": 8
        },
        "evaluation": eval_cfg(8)
    })
}

#[test]
fn a_stopped_stage2_job_resumes_from_its_checkpoint_in_the_database() {
    const UPDATES: u64 = 40;
    let straight = App::start(&scratch("svc-stage2-straight"));
    let id = submit(&straight, stage2_spec(UPDATES));
    let reference = straight.wait_job(id, Duration::from_secs(300));
    assert_eq!(reference["status"], "succeeded", "{reference}");
    straight.stop();

    let dir = scratch("svc-stage2-resume");
    let app = App::start(&dir);
    let id = submit(&app, stage2_spec(UPDATES));
    loop {
        let j = app.get(&format!("/v1/jobs/{id}")).json();
        assert_ne!(j["status"], "succeeded", "finished before the stop: {j}");
        if j["detail"]["done"].as_u64().unwrap_or(0) >= 3 {
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    app.stop();
    // The checkpoint is a row of the database, not a file beside it: another machine sharing
    // the database resumes the job with nothing of this one's disk.
    let work = dir.join("cptrl.db.work");
    if work.exists() {
        std::fs::remove_dir_all(&work).unwrap();
    }
    // Mark the kept checkpoint (under a lease of this test's own, as a worker would write it),
    // so the result shows it was resumed from, not recomputed.
    const MARK: f64 = 12345.0;
    let rt = tokio::runtime::Runtime::new().unwrap();
    let kept_updates = rt.block_on(async {
        use cptrl::store::{Lease, LeaseTerms, Store, WorkerId};
        let store = Store::open(&dir.join("cptrl.db")).await.unwrap();
        let kept = store.artefact(id, "stage2").await.unwrap();
        let mut kept: Value = serde_json::from_slice(&kept.expect("a checkpoint row")).unwrap();
        kept["curve"][0]["objective"] = json!(MARK);
        let owner = WorkerId::new("test").unwrap();
        let claimed = store.claim(&owner, &LeaseTerms::default()).await.unwrap();
        assert_eq!(claimed.map(|j| j.id), Some(id));
        let lease = Lease { job_id: id, owner };
        let bytes = serde_json::to_vec(&kept).unwrap();
        store.put_artefact(&lease, "stage2", &bytes).await.unwrap();
        store.release(&lease).await.unwrap();
        kept["curve"].as_array().unwrap().len() as u64
    });
    assert!((3..UPDATES).contains(&kept_updates), "{kept_updates}");

    let app = App::start(&dir);
    let job = app.wait_job(id, Duration::from_secs(300));
    assert_eq!(job["status"], "succeeded", "{job}");
    // Resumed from the row (the mark survives), and otherwise the uninterrupted run, bit for bit
    // (all but each update's wall time).
    let mut curve = job["result"]["curve"].clone();
    assert_eq!(curve[0]["objective"], json!(MARK));
    curve[0]["objective"] = reference["result"]["curve"][0]["objective"].clone();
    assert_eq!(
        without_wall_times(&curve),
        without_wall_times(&reference["result"]["curve"])
    );
    assert_eq!(job["result"]["policy"], reference["result"]["policy"]);
}

#[test]
fn bad_jobs_are_refused_naming_the_field() {
    let app = App::start(&scratch("svc-badjob"));
    let r = app.send(
        "POST",
        "/v1/jobs",
        &json!({ "kind": "evaluate", "policy": tiny_id(), "evaluation": { "episodes": 0 } }),
    );
    assert_eq!(
        (r.status, r.json()["field"].as_str()),
        (422, Some("evaluation.episodes"))
    );
    // Every refusal names the whole path and says in words what the field takes: no Rust type
    // names, whether serde, a standard parser or our own range check refused it.
    let stage2 =
        |spsa: Value| json!({ "kind": "stage2", "policy": tiny_id(), "stage2": { "spsa": spsa } });
    let bodies = [
        (
            json!({ "kind": "evaluate", "policy": tiny_id(), "evaluation": { "episodes": -5 } }),
            "evaluation.episodes",
            "episodes must be a whole number ≥ 0, got -5",
        ),
        (
            json!({ "kind": "evaluate", "policy": tiny_id(), "evaluation": { "episodes": "abc" } }),
            "evaluation.episodes",
            r#"episodes must be a whole number ≥ 0, got the string "abc""#,
        ),
        (
            stage2(json!({ "episodes": 0 })),
            "stage2.spsa.episodes",
            "spsa.episodes must be in 1..=100000, got 0",
        ),
        (
            stage2(json!({ "perturbations": 5000 })),
            "stage2.spsa.perturbations",
            "spsa.perturbations must be in 1..=4096, got 5000",
        ),
        (
            json!({ "kind": "stage2", "policy": tiny_id(), "stage2": { "objective": "cpt" } }),
            "stage2.objective",
            r#"objective must be an object, got the string "cpt""#,
        ),
    ];
    for (body, field, words) in bodies {
        let r = app.send("POST", "/v1/jobs", &body);
        let detail = r.json()["detail"].as_str().unwrap_or_default().to_owned();
        assert_eq!(
            (r.status, r.json()["field"].as_str()),
            (422, Some(field)),
            "{body}: {detail}"
        );
        assert!(detail.contains(words), "{body}: {detail}");
    }
    for (path, field, words) in [
        (
            "/v1/evaluations/abc",
            "id",
            r#"id must be a whole number, got "abc""#,
        ),
        (
            "/v1/policies?limit=abc",
            "limit",
            r#"limit must be a whole number, got "abc""#,
        ),
        (
            "/v1/jobs?limit=1.5",
            "limit",
            r#"limit must be a whole number, got "1.5""#,
        ),
    ] {
        let r = app.get(path);
        assert_eq!(
            (r.status, r.json()["field"].as_str()),
            (422, Some(field)),
            "{path}: {}",
            r.text()
        );
        assert_eq!(r.json()["detail"], words, "{path}");
    }
    let r = app.send(
        "POST",
        "/v1/jobs",
        &json!({ "kind": "evaluate", "policy": "nope" }),
    );
    assert_eq!(
        (r.status, r.json()["field"].as_str()),
        (422, Some("policy"))
    );
    let r = request(
        app.addr,
        "POST",
        "/v1/jobs",
        &[("Content-Type", "application/json")],
        b"{}",
    );
    assert_eq!(r.status, 401);
    assert_eq!(
        app.get("/v1/jobs?status=sleeping").json()["field"],
        "status"
    );
}

#[test]
fn a_cancelled_job_stops_and_a_stopped_server_resumes_where_it_was() {
    let dir = scratch("svc-resume");
    let cfg = eval_cfg(400);
    let app = App::start(&dir);
    let cancelled = submit(
        &app,
        json!({ "kind": "evaluate", "policy": tiny_id(), "evaluation": cfg }),
    );
    let resumed = submit(
        &app,
        json!({ "kind": "evaluate", "policy": tiny_id(), "evaluation": cfg }),
    );
    let r = app.send("POST", &format!("/v1/jobs/{cancelled}/cancel"), &json!({}));
    assert_eq!(r.status, 200);
    assert_eq!(
        app.wait_job(cancelled, Duration::from_secs(30))["status"],
        "cancelled"
    );
    // Stop while the second job runs, with some chunks committed.
    loop {
        let j = app.get(&format!("/v1/jobs/{resumed}")).json();
        if j["progress"].as_f64().unwrap() > 0.1 {
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    app.stop();
    let app = App::start(&dir);
    let job = app.wait_job(resumed, Duration::from_secs(300));
    assert_eq!(job["status"], "succeeded", "{job}");
    // A graceful stop gives the job back without spending one of its attempts.
    assert_eq!(job["attempts"], 1, "{job}");
    let evaluation = job["result"]["evaluation"].as_i64().unwrap();
    assert_eq!(stored_outcomes(&app, evaluation), reference_outcomes(&cfg));
}

/// A cancelled evaluation, retried, resumes from what it had committed: it ends with every
/// episode of an uninterrupted run, each chunk rolled out once (the process simulated exactly
/// the evaluation's episodes), on a fresh attempt budget. Only a failed or cancelled job can be
/// retried; an unknown one is 404, and retrying takes the token.
#[test]
fn a_cancelled_job_retried_resumes_from_its_committed_episodes() {
    let app = App::start(&scratch("svc-retry"));
    let cfg = eval_cfg(400);
    let id = submit(
        &app,
        json!({ "kind": "evaluate", "policy": tiny_id(), "evaluation": cfg }),
    );
    let t = std::time::Instant::now();
    while app.get(&format!("/v1/jobs/{id}")).json()["progress"]
        .as_f64()
        .unwrap()
        < 0.2
    {
        assert!(t.elapsed() < Duration::from_secs(120), "no progress");
        std::thread::sleep(Duration::from_millis(20));
    }
    assert_eq!(
        app.send("POST", &format!("/v1/jobs/{id}/cancel"), &json!({}))
            .status,
        200
    );
    assert_eq!(
        app.wait_job(id, Duration::from_secs(30))["status"],
        "cancelled"
    );
    let evaluations = app.get("/v1/evaluations").json();
    let stored = evaluations["items"]
        .as_array()
        .unwrap()
        .iter()
        .find(|e| e["job_id"] == id)
        .unwrap()
        .clone();
    let committed = stored["episodes_done"].as_i64().unwrap();
    assert!(committed > 0 && committed < 400, "{stored}");

    let unauthorised = request(app.addr, "POST", &format!("/v1/jobs/{id}/retry"), &[], b"");
    assert_eq!(unauthorised.status, 401);
    let r = app.send("POST", &format!("/v1/jobs/{id}/retry"), &json!({}));
    assert_eq!(r.status, 200, "{}", r.text());
    assert_eq!(r.json()["status"], "queued");
    let job = app.wait_job(id, Duration::from_secs(300));
    assert_eq!(job["status"], "succeeded", "{job}");
    assert_eq!(job["attempts"], 1, "a fresh budget: {job}");
    let evaluation = job["result"]["evaluation"].as_i64().unwrap();
    assert_eq!(evaluation, stored["id"].as_i64().unwrap());
    assert_eq!(stored_outcomes(&app, evaluation), reference_outcomes(&cfg));
    let metrics = app.get("/metrics").text();
    assert!(
        metrics.contains("cptrl_episodes_simulated_total 400\n"),
        "each episode rolled out once: {metrics}"
    );

    let again = app.send("POST", &format!("/v1/jobs/{id}/retry"), &json!({}));
    assert_eq!(again.status, 409, "{}", again.text());
    assert_eq!(
        app.send("POST", "/v1/jobs/999999/retry", &json!({})).status,
        404
    );
}

/// An episode of `scenario` from `seed`, walked a few steps: the env, its start, each world
/// state as act-scene takes it, and the action the tiny served model picks greedily on the
/// simulator's own observation of the last of them.
fn walked_scenes(
    scenario: ScenarioConfig,
    seed: u64,
) -> (Env, cptrl::sim::Vec2, Vec<Value>, usize) {
    let scenario = std::sync::Arc::new(scenario);
    let mut env = Env::new(std::sync::Arc::clone(&scenario)).unwrap();
    env.reset(seed).unwrap();
    let start = env.world().robot();
    let mut scenes = vec![];
    let snapshot = |env: &Env| {
        let w = env.world();
        json!({
            "robot": [w.robot().x, w.robot().y],
            "goal": [w.goal().x, w.goal().y],
            "pedestrians": w.pedestrians().iter().map(|p| [p.position.x, p.position.y]).collect::<Vec<_>>(),
        })
    };
    scenes.push(snapshot(&env));
    for a in [4, 12, 20] {
        env.step(a).unwrap();
        scenes.push(snapshot(&env));
    }
    let mut obs = vec![0.0f32; scenario.observation.len()];
    env.write_observation(&mut obs);
    let policy = Policy::from_bytes(&tiny_model(21, Naming::Cptrl, HeadStyle::Gemm)).unwrap();
    let out = policy.engine.run(&obs, 1).unwrap();
    let logits = policy.head.logits(&out.features);
    let best = (0..logits.len())
        .max_by(|&a, &b| logits[a].total_cmp(&logits[b]))
        .unwrap();
    (env, start, scenes, best)
}

#[test]
fn act_scene_renders_what_the_simulator_rendered() {
    let app = App::start(&scratch("svc-scene"));
    // Walk an episode a few steps, keeping each world state, then ask the server to act on them.
    let (env, start, scenes, best) = walked_scenes(tiny_scenario(), 77);

    let body = json!({ "scenes": scenes, "start": [start.x, start.y], "mode": "greedy" });
    let r = app.send(
        "POST",
        &format!("/v1/policies/{}/act-scene", tiny_id()),
        &body,
    );
    assert_eq!(r.status, 200, "{}", r.text());
    let a = &r.json()["actions"][0];
    assert_eq!(a["action"], best);
    // The velocity comes back in the world frame: the simulator's own mapping of the action.
    let w = env.world();
    let v = w.frame().dir_to_world(w.action_velocity(best).unwrap());
    assert!((a["velocity_mps"][0].as_f64().unwrap() - v.x).abs() < 1e-12);
    assert!((a["velocity_mps"][1].as_f64().unwrap() - v.y).abs() < 1e-12);

    let no_start = json!({ "scenes": scenes });
    let r = app.send(
        "POST",
        &format!("/v1/policies/{}/act-scene", tiny_id()),
        &no_start,
    );
    assert_eq!((r.status, r.json()["field"].as_str()), (422, Some("start")));
    let too_many = json!({ "scenes": [scenes[0], scenes[0], scenes[0], scenes[0], scenes[0]], "start": [0, 0] });
    let r = app.send(
        "POST",
        &format!("/v1/policies/{}/act-scene", tiny_id()),
        &too_many,
    );
    assert_eq!(
        (r.status, r.json()["field"].as_str()),
        (422, Some("scenes"))
    );
}

/// Obstacles posted with the scenes are drawn as the simulator draws its own: an episode
/// among the pillars, posted with the pillars, gets the action the engine picks on the
/// simulator's observation — and other probabilities than the same scenes posted without them.
#[test]
fn act_scene_draws_posted_obstacles_as_the_simulator_does() {
    let app = App::start(&scratch("svc-scene-obstacles"));
    let pillars: ScenarioConfig =
        serde_json::from_str(include_str!("../../configs/scenarios/pillars.json")).unwrap();
    let among = ScenarioConfig {
        obstacles: pillars.obstacles.clone(),
        ..tiny_scenario()
    };
    let (_, start, scenes, best) = walked_scenes(among, 78);
    let path = format!("/v1/policies/{}/act-scene", tiny_id());
    let ask = |obstacles: Option<&cptrl::sim::walls::ObstacleSpec>| {
        let mut body = json!({ "scenes": scenes, "start": [start.x, start.y], "mode": "greedy" });
        if let Some(o) = obstacles {
            body["obstacles"] = serde_json::to_value(o).unwrap();
        }
        let r = app.send("POST", &path, &body);
        assert_eq!(r.status, 200, "{}", r.text());
        r.json()["actions"][0].clone()
    };
    let among = ask(Some(&pillars.obstacles));
    assert_eq!(among["action"], best);
    assert_ne!(among["probabilities"], ask(None)["probabilities"]);

    let bowtie = json!([[[0, 0], [2, 2], [2, 0], [0, 1]]]);
    let r = app.send(
        "POST",
        &path,
        &json!({ "scenes": [scenes[0]], "start": [0, 0], "obstacles": bowtie }),
    );
    assert_eq!(
        (r.status, r.json()["field"].as_str()),
        (422, Some("obstacles"))
    );
}

#[test]
fn shipped_models_are_evaluated_once_as_the_manifest_says() {
    let dir = scratch("svc-shipped");
    let cfg = eval_cfg(8);
    std::fs::write(
        dir.join("models").join("evaluations.json"),
        json!({ "evaluations": [cfg] }).to_string(),
    )
    .unwrap();
    let app = App::start(&dir);
    let jobs = app.get("/v1/jobs").json()["items"].clone();
    assert_eq!(jobs.as_array().unwrap().len(), 1, "{jobs}");
    let id = jobs[0]["id"].as_i64().unwrap();
    let job = app.wait_job(id, Duration::from_secs(120));
    let evaluation = job["result"]["evaluation"].as_i64().unwrap();
    assert_eq!(stored_outcomes(&app, evaluation), reference_outcomes(&cfg));
    app.stop();
    let app = App::start(&dir);
    assert_eq!(
        app.get("/v1/jobs").json()["items"]
            .as_array()
            .unwrap()
            .len(),
        1,
        "not again"
    );
}

#[test]
fn a_reproduce_job_stores_its_models_and_evaluations_for_comparison() {
    let app = App::start(&scratch("svc-reproduce"));
    let spec = json!({
        "kind": "reproduce",
        "stage1": tiny_id(),
        "config": {
            "stage2": { "updates": 1, "spsa": { "perturbations": 1, "episodes": 2 }, "max_envs": 8 },
            "test_episodes": 6,
            "conditions": [10]
        }
    });
    let id = submit(&app, spec);
    let job = app.wait_job(id, Duration::from_secs(300));
    assert_eq!(job["status"], "succeeded", "{job}");
    let evaluations = job["result"]["evaluations"].as_array().unwrap().clone();
    assert_eq!(
        evaluations.len(),
        4,
        "Stage 1 and three Stage 2 heads, one condition"
    );
    let rows = job["result"]["results"]["rows"].as_array().unwrap();
    for (e, row) in evaluations.iter().zip(rows) {
        assert_eq!(e["model"], row["model"]);
        let served = app
            .get(&format!("/v1/evaluations/{}", e["evaluation"]))
            .json();
        // The stored episodes give the experiment's own table.
        assert_eq!(
            served["summary"]["rewards"]["mean"],
            row["summary"]["rewards"]["mean"]
        );
    }
    // The Stage 2 children name the given Stage 1 as parent.
    let children = app
        .get(&format!("/v1/policies?parent={}", tiny_id()))
        .json();
    assert_eq!(children["items"].as_array().unwrap().len(), 3);
    let ids: Vec<String> = evaluations
        .iter()
        .map(|e| e["evaluation"].to_string())
        .collect();
    let cmp = app
        .get(&format!("/v1/compare?evaluations={}", ids.join(",")))
        .json();
    assert_eq!(cmp["same_seeds"], true);
}

/// A sweep queues one Stage 2 job per grid point (and an evaluation of its Stage 1) on the same
/// seeds; its frontier's statistics are those of the stored episodes, and the marked points are
/// exactly the ones no other point beats on both criteria (checked by brute force here).
#[test]
fn a_sweep_queues_a_stage2_per_point_and_its_frontier_marks_the_non_dominated() {
    let app = App::start(&scratch("svc-sweep"));
    let spec = json!({
        "kind": "sweep",
        "stage1": tiny_id(),
        "grid": { "lambda": [1, 4], "cvar_alpha": [0.25] },
        "stage2": { "updates": 1, "spsa": { "perturbations": 1, "episodes": 2 }, "max_envs": 8 },
        "evaluation": eval_cfg(8)
    });
    let id = submit(&app, spec);
    // A sweep is done when its jobs are: while any runs it is running, its progress theirs.
    let (started, mut seen_running) = (std::time::Instant::now(), false);
    let job = loop {
        let j = app.get(&format!("/v1/jobs/{id}")).json();
        if let Some(c) = j.get("children") {
            let unfinished = c["queued"].as_u64().unwrap() + c["running"].as_u64().unwrap();
            let expected = if unfinished > 0 {
                "running"
            } else {
                "succeeded"
            };
            assert_eq!(j["status"], expected, "{j}");
            assert_eq!(j["detail"]["done"].as_u64().unwrap(), 4 - unfinished, "{j}");
            seen_running |= unfinished > 0;
        }
        if j["status"] == "succeeded" {
            break j;
        }
        assert!(started.elapsed() < Duration::from_secs(300), "{j}");
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(
        seen_running,
        "the sweep was seen running with its jobs: {job}"
    );
    assert_eq!(
        (
            job["progress"].as_f64(),
            job["children"]["succeeded"].as_u64()
        ),
        (Some(1.0), Some(4))
    );
    let children = job["result"]["children"].as_array().unwrap().clone();
    let labels: Vec<&str> = children
        .iter()
        .map(|c| c["label"].as_str().unwrap())
        .collect();
    assert_eq!(
        labels,
        ["CPT λ=1 p_ref=0.5 tk", "CPT λ=4 p_ref=0.5 tk", "CVaR_0.25"]
    );
    let mut jobs = vec![job["result"]["stage1_job"].as_i64().unwrap()];
    jobs.extend(children.iter().map(|c| c["job"].as_i64().unwrap()));
    for &child in &jobs {
        let j = app.wait_job(child, Duration::from_secs(300));
        assert_eq!(j["status"], "succeeded", "{j}");
        assert!(
            j["finished_ms"].as_i64() <= job["finished_ms"].as_i64(),
            "it ends with the last: {job}"
        );
    }
    let second = app.get(&format!("/v1/jobs/{}", jobs[2])).json();
    let policy = app
        .get(&format!(
            "/v1/policies/{}",
            second["result"]["policy"].as_str().unwrap()
        ))
        .json();
    assert!(
        policy["name"]
            .as_str()
            .unwrap()
            .ends_with("CPT λ=4 p_ref=0.5 tk"),
        "{policy}"
    );
    assert_eq!(
        second["params"]["stage2"]["objective"]["params"]["utility"]["lambda"],
        4.0
    );

    let f = app.get(&format!("/v1/jobs/{id}/frontier")).json();
    assert_eq!(f["same_seeds"], true, "{f}");
    assert_eq!(f["pending"].as_array().unwrap().len(), 0);
    assert_eq!(f["progress"], 1.0);
    let points = f["points"].as_array().unwrap();
    assert_eq!(points.len(), 4);
    assert_eq!(points[0]["label"], "Stage 1");
    for p in points {
        let rewards: Vec<f64> = stored_outcomes(&app, p["evaluation"].as_i64().unwrap())
            .iter()
            .map(|o| o.reward)
            .collect();
        let mean = rewards.iter().sum::<f64>() / rewards.len() as f64;
        assert!((p["mean"].as_f64().unwrap() - mean).abs() < 1e-12, "{p}");
        let min = rewards.iter().copied().fold(f64::INFINITY, f64::min);
        assert!(p["q01"].as_f64().unwrap() >= min && p["cvar_25"].as_f64().unwrap() >= min);
    }
    let get = |p: &Value, k: &str| p[k].as_f64().unwrap();
    for (x, y, mark) in [
        ("mean", "q01", "mean_q01"),
        ("mean", "cvar_25", "mean_cvar_25"),
    ] {
        for p in points {
            let beaten = points.iter().any(|o| {
                get(o, x) >= get(p, x)
                    && get(o, y) >= get(p, y)
                    && (get(o, x) > get(p, x) || get(o, y) > get(p, y))
            });
            assert_eq!(p["frontier"][mark], !beaten, "{mark}: {p}");
        }
    }
    // Any evaluations on the same seeds have a frontier; other seeds, or a job that is not a
    // sweep, are refused by name.
    let ids: Vec<String> = points.iter().map(|p| p["evaluation"].to_string()).collect();
    let again = app
        .get(&format!("/v1/frontier?evaluations={}", ids.join(",")))
        .json();
    assert_eq!(again["points"].as_array().unwrap().len(), 4);
    assert_eq!(again["points"][1]["mean"], points[1]["mean"]);
    let other = submit(
        &app,
        json!({ "kind": "evaluate", "policy": tiny_id(), "evaluation": EvalConfig { seed_base: 9_000, ..eval_cfg(8) } }),
    );
    let other = app.wait_job(other, Duration::from_secs(120))["result"]["evaluation"].clone();
    let r = app.get(&format!("/v1/frontier?evaluations={},{other}", ids[0]));
    assert_eq!(r.status, 422, "{}", r.text());
    assert!(r.text().contains("same seeds"), "{}", r.text());
    let r = app.get(&format!("/v1/jobs/{}/frontier", jobs[1]));
    assert_eq!((r.status, r.json()["field"].as_str()), (422, Some("id")));
    assert!(r.text().contains("only sweeps"), "{}", r.text());
    let r = app.send(
        "POST",
        "/v1/jobs",
        &json!({ "kind": "sweep", "stage1": tiny_id(), "grid": { "lambda": (0..65).collect::<Vec<_>>() } }),
    );
    assert_eq!(r.status, 422);
    assert!(
        r.text().contains("grid") && r.text().contains("65"),
        "{}",
        r.text()
    );
}
