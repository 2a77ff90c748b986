use std::time::{Duration, Instant};
fn p50(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2] * 1e3
}
fn main() {
    let path = std::env::args().nth(1).unwrap();
    let kind = match std::env::args().nth(2).as_deref() {
        Some("ort") => cptrl_policy::EngineKind::Ort,
        _ => cptrl_policy::EngineKind::Direct,
    };
    let p = cptrl_policy::Policy::load(std::path::Path::new(&path), kind).unwrap();
    let len = p.file.frames * p.file.height_px * p.file.width_px;
    let obs: Vec<f32> = (0..len).map(|i| (i % 255) as f32 / 255.0).collect();
    let mut junk = vec![0u8; 4 << 20];
    for round in 0..3 {
        for mode in [
            "none",
            "sleep400",
            "busy400",
            "pollute",
            "sleep1000",
            "busy1000",
            "thread",
        ] {
            let mut t = vec![];
            let deadline = Instant::now() + Duration::from_millis(1500);
            while Instant::now() < deadline {
                match mode {
                    "sleep400" => std::thread::sleep(Duration::from_micros(400)),
                    "sleep1000" => std::thread::sleep(Duration::from_micros(1000)),
                    "busy400" | "busy1000" => {
                        let us = if mode == "busy400" { 400 } else { 1000 };
                        let s = Instant::now();
                        while s.elapsed() < Duration::from_micros(us) {
                            std::hint::spin_loop();
                        }
                    }
                    "pollute" => {
                        let s = Instant::now();
                        let mut k = 0u64;
                        while s.elapsed() < Duration::from_micros(400) {
                            for b in junk.iter_mut().step_by(64) {
                                *b = b.wrapping_add(1);
                                k += 1;
                            }
                        }
                        std::hint::black_box(k);
                    }
                    _ => {}
                }
                let s = Instant::now();
                if mode == "thread" {
                    let o = obs.clone();
                    let e = p.engine.clone();
                    std::thread::sleep(Duration::from_micros(400));
                    let s2 = Instant::now();
                    let (tx, rx) = std::sync::mpsc::channel();
                    rayon::spawn(move || {
                        let _ = tx.send(e.run(&o, 1).unwrap());
                    });
                    std::hint::black_box(rx.recv().unwrap());
                    t.push(s2.elapsed().as_secs_f64());
                    continue;
                }
                std::hint::black_box(p.engine.run(&obs, 1).unwrap());
                t.push(s.elapsed().as_secs_f64());
            }
            println!(
                "round {round} {mode:>9}: p50 {:.3} ms ({} calls)",
                p50(t.clone()),
                t.len()
            );
        }
    }
}
