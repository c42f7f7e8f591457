//! End-to-end tests of the `pthink` binary.

use std::process::Command;

fn pthink(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_pthink"))
        .args(args)
        .output()
        .expect("run pthink")
}

/// Writes a tiny model directory with seeded random int8 weights at `dir`.
fn init_tiny_int8(dir: &str) {
    pthink_ok(&[
        "init",
        "--preset",
        "tiny",
        "--precision",
        "int8",
        "--out",
        dir,
    ]);
}

/// Runs a command that must fail; returns its stderr.
fn pthink_err(args: &[&str]) -> String {
    let out = pthink(args);
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(!out.status.success(), "pthink {args:?} succeeded: {err}");
    err
}

/// Runs a command that must succeed (its stderr in the failure message).
fn pthink_ok(args: &[&str]) -> std::process::Output {
    let out = pthink(args);
    assert!(
        out.status.success(),
        "pthink {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn json(out: &std::process::Output) -> serde_json::Value {
    assert!(
        out.status.success(),
        "pthink failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("one JSON object on stdout")
}

#[test]
fn eval_json_has_the_documented_keys() {
    let v = json(&pthink(&[
        "eval",
        "--agent",
        "expert",
        "--split",
        "val_unseen",
        "--episodes",
        "20",
        "--json",
    ]));
    for key in ["episodes", "NE", "OSR", "SR", "SPL"] {
        assert!(v.get(key).is_some(), "missing {key} in {v}");
    }
    assert_eq!(v["episodes"], 20);
    assert!(v["SR"].as_f64().unwrap() >= 95.0);
    let r = json(&pthink(&[
        "eval",
        "--agent",
        "random",
        "--split",
        "val_unseen",
        "--episodes",
        "20",
        "--json",
    ]));
    assert!(r["SR"].as_f64().unwrap() < v["SR"].as_f64().unwrap());
}

#[test]
fn generated_files_evaluate_like_in_memory_splits() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path().to_str().unwrap();
    pthink_ok(&[
        "sim",
        "generate",
        "--split",
        "rxr_val_unseen",
        "--out",
        d,
        "--episodes",
        "8",
    ]);
    assert!(dir
        .path()
        .join("rxr_val_unseen/rxr_val_unseen.json.gz")
        .exists());
    assert!(dir
        .path()
        .join("rxr_val_unseen/rxr_val_unseen_gt.json.gz")
        .exists());
    let from_files = json(&pthink(&[
        "eval",
        "--agent",
        "expert",
        "--split",
        "rxr_val_unseen",
        "--data",
        d,
        "--json",
    ]));
    let in_memory = json(&pthink(&[
        "eval",
        "--agent",
        "expert",
        "--split",
        "rxr_val_unseen",
        "--episodes",
        "8",
        "--json",
    ]));
    for key in ["episodes", "NE", "OSR", "SR", "SPL", "nDTW", "steps"] {
        assert_eq!(from_files[key], in_memory[key], "{key}");
    }
}

#[test]
fn render_writes_the_strip_and_the_map() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path().to_str().unwrap();
    pthink_ok(&[
        "sim",
        "render",
        "--split",
        "val_unseen",
        "--episode",
        "3",
        "--out",
        d,
        "--resolution",
        "64",
        "--frames",
        "4",
    ]);
    for name in ["val_unseen_3_frames.png", "val_unseen_3_map.png"] {
        let bytes = std::fs::read(dir.path().join(name)).unwrap();
        assert_eq!(&bytes[1..4], b"PNG", "{name}");
    }
    let strip = pthink_sim::map::decode_png(
        &std::fs::read(dir.path().join("val_unseen_3_frames.png")).unwrap(),
    )
    .unwrap();
    assert_eq!(strip.height, 64);
    assert_eq!(strip.width, 4 * 64 + 3 * 4);
}

#[test]
fn render_replays_a_recorded_agents_actions() {
    let dir = tempfile::tempdir().unwrap();
    let path = |n: &str| dir.path().join(n).to_str().unwrap().to_owned();
    let render = |out: &str, records: Option<&str>, id: &str| {
        let mut args = vec![
            "sim",
            "render",
            "--split",
            "val_unseen",
            "--episode",
            id,
            "--out",
            out,
            "--resolution",
            "32",
            "--frames",
            "3",
        ];
        if let Some(r) = records {
            args.extend(["--records", r]);
        }
        pthink(&args)
    };
    for agent in ["expert", "forward"] {
        let records = path(&format!("{agent}.jsonl"));
        pthink_ok(&[
            "eval",
            "--agent",
            agent,
            "--episodes",
            "2",
            "--records",
            &records,
        ]);
    }
    let first: serde_json::Value = serde_json::from_str(
        std::fs::read_to_string(path("expert.jsonl"))
            .unwrap()
            .lines()
            .next()
            .unwrap(),
    )
    .unwrap();
    let id = first["episode_id"].to_string();
    let map = |out: &str| std::fs::read(format!("{out}/val_unseen_{id}_map.png")).unwrap();
    let (plain, expert, forward) = (path("plain"), path("expert"), path("forward"));
    assert!(render(&plain, None, &id).status.success());
    assert!(render(&expert, Some(&path("expert.jsonl")), &id)
        .status
        .success());
    assert!(render(&forward, Some(&path("forward.jsonl")), &id)
        .status
        .success());
    // The expert's recorded actions retrace the expert's path; the forward agent's do not.
    assert_eq!(map(&expert), map(&plain));
    assert_ne!(map(&forward), map(&plain));
    // An episode the file has no record of is named.
    let out = render(&path("none"), Some(&path("forward.jsonl")), "99");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("no record of episode 99"),
        "{err}"
    );
}

#[test]
fn bad_arguments_give_clear_errors() {
    let err = pthink_err(&["eval", "--agent", "expert", "--split", "val_unknown"]);
    assert!(
        err.contains("val_unknown") && err.contains("val_unseen"),
        "{err}"
    );
    let err = pthink_err(&[
        "sim",
        "render",
        "--split",
        "val_unseen",
        "--episode",
        "99999",
        "--out",
        "/tmp/pthink-none",
    ]);
    assert!(err.contains("99999"), "{err}");
    let err = pthink_err(&[
        "eval",
        "--agent",
        "expert",
        "--split",
        "train",
        "--data",
        "/nonexistent/dir",
    ]);
    assert!(
        err.contains("/nonexistent/dir/train/train.json.gz"),
        "{err}"
    );
    // A device this build cannot use is refused before anything is loaded.
    let err = pthink_err(&["demo", "--device", "tpu:0"]);
    assert!(err.contains("unknown device kind `tpu`"), "{err}");
    if !cfg!(feature = "cuda") {
        let err = pthink_err(&["bench", "episodes", "--device", "cuda"]);
        assert!(err.contains("--features cuda"), "{err}");
    }
}

#[test]
fn bench_episodes_smoke() {
    // A smoke test of the benchmark command: it runs and reports its keys. No timing assertion.
    let v = json(&pthink(&[
        "bench",
        "episodes",
        "--preset",
        "tiny",
        "--episodes",
        "2",
        "--json",
    ]));
    for key in ["ours_s_per_episode", "baseline_s_per_episode", "ratio"] {
        assert!(
            v[key].as_f64().is_some_and(|x| x.is_finite() && x > 0.0),
            "{key} in {v}"
        );
    }
    assert_eq!(v["episodes"], 2);
    assert_eq!(v["device"], "cpu");
    assert_eq!(v["ablations"].as_array().unwrap().len(), 4);
    // Whole episodes: the projection is the measurement.
    let o = &v["ours"];
    let (m, p) = (
        o["s_per_episode"].as_f64(),
        o["projected_s_per_episode"].as_f64(),
    );
    assert!(
        (m.unwrap() - p.unwrap()).abs() < 1e-9 * m.unwrap().max(1.0),
        "{o}"
    );
    assert_eq!(o["calls_per_episode"], o["whole_calls_per_episode"], "{o}");
    // The decision by phase: all six (tiny's PG-VLA reads progress), each with a positive
    // floor, and together about the first row's time per call.
    let phases = v["phases"].as_array().unwrap();
    let names: Vec<&str> = phases.iter().map(|p| p["name"].as_str().unwrap()).collect();
    assert_eq!(
        names,
        [
            "vision tower",
            "projector",
            "PRM prefill",
            "PRM decode",
            "PG-VLA prefill",
            "PG-VLA decode"
        ]
    );
    assert!(
        phases.iter().all(|p| p["floor_ms"].as_f64().unwrap() > 0.0),
        "{v}"
    );
    let sum: f64 = phases
        .iter()
        .map(|p| p["ms_per_call"].as_f64().unwrap())
        .sum();
    let call = o["ms_per_call"].as_f64().unwrap();
    assert!(
        sum <= call * 1.01 && sum >= call * 0.5,
        "phases {sum} ms of a {call} ms call"
    );
    // Linux reports the peak resident memory (the process holds at least its models).
    if cfg!(target_os = "linux") {
        assert!(v["peak_rss_mb"].as_f64().is_some_and(|mb| mb > 1.0), "{v}");
    }
}

#[test]
fn bench_episodes_cut_to_the_first_actions() {
    let v = json(&pthink(&[
        "bench",
        "episodes",
        "--preset",
        "tiny",
        "--episodes",
        "1",
        "--max-actions",
        "4",
        "--json",
    ]));
    assert_eq!(v["max_actions"], 4);
    let whole = v["actions_per_episode"].as_f64().unwrap();
    assert!(whole > 4.0, "{v}");
    // One action a call for the baseline, 3 for ours: 4 actions are 4 and 2 calls.
    assert_eq!(v["baseline"]["calls_per_episode"].as_f64(), Some(4.0));
    assert_eq!(v["ours"]["calls_per_episode"].as_f64(), Some(2.0));
    assert_eq!(
        v["baseline"]["whole_calls_per_episode"].as_f64(),
        Some(whole)
    );
    assert_eq!(
        v["ours"]["whole_calls_per_episode"].as_f64(),
        Some((whole / 3.0).ceil())
    );
    let b = &v["baseline"];
    let projected = b["ms_per_call"].as_f64().unwrap() * whole / 1e3;
    assert!((b["projected_s_per_episode"].as_f64().unwrap() - projected).abs() < 1e-9);
    let e = pthink_err(&[
        "bench",
        "episodes",
        "--preset",
        "tiny",
        "--max-actions",
        "0",
    ]);
    assert!(e.contains("--max-actions 0"), "{e}");
}

#[test]
fn bench_episodes_times_a_model_directory() {
    let d = tempfile::tempdir().unwrap();
    let dir = d.path().join("tiny");
    let dir_s = dir.to_str().unwrap();
    init_tiny_int8(dir_s);
    // Without the variable that scripts/test.sh exports, so that the binary picks.
    let v = json(
        &Command::new(env!("CARGO_BIN_EXE_pthink"))
            .args([
                "bench",
                "episodes",
                "--model",
                dir_s,
                "--episodes",
                "1",
                "--max-actions",
                "3",
                "--json",
            ])
            .env_remove("RAYON_NUM_THREADS")
            .output()
            .expect("run pthink"),
    );
    assert_eq!(v["preset"], dir_s, "{v}");
    assert_eq!(v["ours"]["calls_per_episode"].as_f64(), Some(1.0), "{v}");
    // tiny is narrow: the binary runs it on one matmul thread unless told otherwise.
    assert_eq!(v["threads"], 1, "{v}");
    let missing = d.path().join("missing");
    let e = pthink_err(&["bench", "episodes", "--model", missing.to_str().unwrap()]);
    assert!(e.contains(missing.to_str().unwrap()), "{e}");
    let e = pthink_err(&["bench", "episodes", "--model", dir_s, "--preset", "tiny"]);
    assert!(e.contains("cannot be used with"), "{e}");
}

#[test]
fn pretrain_then_train_from_the_base_on_the_tiny_preset() {
    let d = tempfile::tempdir().unwrap();
    let base = d.path().join("base");
    let base_s = base.to_str().unwrap();
    pthink_ok(&["pretrain", "--preset", "tiny", "--out", base_s]);
    assert!(base.join("model/pgvla.f32.safetensors").exists());
    let rep = pthink_ok(&[
        "report",
        "--base",
        base_s,
        "--out",
        d.path().join("rep").to_str().unwrap(),
    ]);
    let text = String::from_utf8_lossy(&rep.stdout);
    assert!(
        text.contains("caption room") && text.contains("inverse dynamics"),
        "{text}"
    );
    let run = d.path().join("run");
    pthink_ok(&[
        "train",
        "--preset",
        "tiny",
        "--variant",
        "no-progress",
        "--base",
        base_s,
        "--out",
        run.to_str().unwrap(),
        "--max-steps",
        "2",
        "--set",
        "eval_episodes=0",
        "--set",
        "dagger_episodes=1",
    ]);
    // The report can be made on val_seen (where choices are made), not on train.
    let rep = d.path().join("rep_seen");
    let run_arg = format!("np={}", run.display());
    pthink_ok(&[
        "report",
        "--run",
        &run_arg,
        "--split",
        "val_seen",
        "--episodes",
        "2",
        "--rxr-episodes",
        "0",
        "--alignment-episodes",
        "0",
        "--precision",
        "f32",
        "--out",
        rep.to_str().unwrap(),
    ]);
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(rep.join("np.json")).unwrap()).unwrap();
    assert_eq!(v["val_seen"]["summary"]["episodes"], 2, "{v}");
    assert!(v.get("val_unseen").is_none(), "{v}");
    let err = pthink_err(&["report", "--run", &run_arg, "--split", "train"]);
    assert!(err.contains("--split train"), "{err}");
    // A directory that holds no base is refused with its name.
    let err = pthink_err(&[
        "train",
        "--preset",
        "tiny",
        "--base",
        d.path().to_str().unwrap(),
        "--out",
        d.path().join("run2").to_str().unwrap(),
    ]);
    assert!(err.contains("pthink pretrain"), "{err}");
}

#[test]
fn train_export_demo_on_the_tiny_preset() {
    let d = tempfile::tempdir().unwrap();
    let run = d.path().join("run");
    let run_s = run.to_str().unwrap();
    pthink_ok(&[
        "train",
        "--preset",
        "tiny",
        "--variant",
        "full",
        "--out",
        run_s,
        "--max-steps",
        "2",
        "--set",
        "eval_episodes=0",
        "--set",
        "dagger_episodes=1",
    ]);
    let log = std::fs::read_to_string(run.join("log.jsonl")).unwrap();
    for stage in ["sapp", "pgpp", "ppcf"] {
        assert!(
            log.contains(&format!("\"stage\":\"{stage}\"")),
            "no {stage} step in the log"
        );
    }
    // A second train into the same directory without --resume is refused; --resume finishes
    // at once (nothing left to do).
    let again = pthink_err(&["train", "--preset", "tiny", "--out", run_s]);
    assert!(again.contains("--resume"), "{again}");
    assert!(pthink(&["train", "--resume", "--out", run_s])
        .status
        .success());
    // Settings given with --resume are refused by name, not silently ignored.
    let e = pthink_err(&[
        "train",
        "--resume",
        "--out",
        run_s,
        "--max-steps",
        "9",
        "--set",
        "dagger_rounds=0",
    ]);
    assert!(
        e.contains("--max-steps, --set") && e.contains("run.json"),
        "{e}"
    );
    let model = d.path().join("model");
    let v = json(&pthink(&[
        "export",
        "--run",
        run_s,
        "--out",
        model.to_str().unwrap(),
        "--episodes",
        "1",
        "--json",
    ]));
    assert!(v["compared"].as_u64().unwrap() > 0, "{v}");
    for f in [
        "prm.int8.safetensors",
        "pgvla.int8.safetensors",
        "prm.f16.safetensors",
        "pgvla.f16.safetensors",
        "config.json",
        "tokenizer.json",
    ] {
        assert!(model.join(f).exists(), "export wrote no {f}");
    }
    let demo = d.path().join("demo");
    let v = json(&pthink(&[
        "demo",
        "--model",
        model.to_str().unwrap(),
        "--episodes",
        "1",
        "--json",
        "--out",
        demo.to_str().unwrap(),
    ]));
    assert_eq!(v["summary"]["episodes"], 1, "{v}");
    assert!(demo.join("index.html").exists());
    // Bad settings are named.
    let bad = pthink(&[
        "train",
        "--preset",
        "tiny",
        "--out",
        d.path().join("x").to_str().unwrap(),
        "--set",
        "no_such=1",
    ]);
    assert!(String::from_utf8_lossy(&bad.stderr).contains("no_such"));
    let bad = pthink(&[
        "train",
        "--preset",
        "tiny",
        "--variant",
        "nope",
        "--out",
        d.path().join("y").to_str().unwrap(),
    ]);
    assert!(String::from_utf8_lossy(&bad.stderr).contains("unknown variant `nope`"));
}

#[test]
fn trains_on_trajectories_in_the_offline_layout() {
    let d = tempfile::tempdir().unwrap();
    let data = d.path().join("offline");
    pthink_ok(&[
        "sim",
        "trajectories",
        "--episodes",
        "3",
        "--resolution",
        "48",
        "--out",
        data.to_str().unwrap(),
    ]);
    assert!(data.join("episodes.json").exists());
    let run = d.path().join("run");
    pthink_ok(&[
        "train",
        "--preset",
        "tiny",
        "--variant",
        "sapp-prefix",
        "--offline",
        data.to_str().unwrap(),
        "--out",
        run.to_str().unwrap(),
        "--max-steps",
        "2",
    ]);
    assert!(run.join("model/prm.f32.safetensors").exists());
}

/// The README's main job runs the shipped model (models/small) with nothing else.
#[test]
fn demo_runs_the_bundled_trained_model() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    for f in [
        "config.json",
        "tokenizer.json",
        "prm.int8.safetensors",
        "pgvla.int8.safetensors",
    ] {
        assert!(
            root.join("models/small").join(f).exists(),
            "models/small/{f} is not in the repository"
        );
    }
    let d = tempfile::tempdir().unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_pthink"))
        .current_dir(root)
        .args([
            "demo",
            "--episodes",
            "2",
            "--json",
            "--out",
            d.path().to_str().unwrap(),
        ])
        .output()
        .unwrap();
    let v = json(&out);
    assert_eq!(v["summary"]["episodes"], 2, "{v}");
    for k in ["NE", "OSR", "SR", "SPL", "seconds_per_episode"] {
        assert!(v["summary"].get(k).is_some(), "no {k} in {v}");
    }
    let html = std::fs::read_to_string(d.path().join("index.html")).unwrap();
    assert!(html.contains("progress (PRM)") && html.contains("_map.png"));
}

#[test]
fn info_loads_every_weights_file_and_names_a_truncated_one() {
    let dir = tempfile::tempdir().unwrap();
    let m = dir.path().join("m");
    let ms = m.to_str().unwrap();
    init_tiny_int8(ms);
    let out = pthink_ok(&["info", "--model", ms]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert_eq!(text.matches("tensors, loads").count(), 2, "{text}");
    // Cut the PRM's file short: info fails, naming it.
    let f = m.join("prm.int8.safetensors");
    let bytes = std::fs::read(&f).unwrap();
    std::fs::write(&f, &bytes[..bytes.len() / 2]).unwrap();
    let err = pthink_err(&["info", "--model", ms]);
    assert!(
        err.contains("prm.int8.safetensors") && err.contains("do not load"),
        "{err}"
    );
}

#[test]
fn eval_records_one_line_per_episode_and_the_oracle_progress_runs() {
    let dir = tempfile::tempdir().unwrap();
    let records = dir.path().join("expert.jsonl");
    let v = json(&pthink(&[
        "eval",
        "--agent",
        "expert",
        "--episodes",
        "6",
        "--json",
        "--records",
        records.to_str().unwrap(),
    ]));
    let text = std::fs::read_to_string(&records).unwrap();
    let lines: Vec<serde_json::Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 6);
    let wins = lines.iter().filter(|r| r["success"] == true).count();
    assert_eq!(100.0 * wins as f64 / 6.0, v["SR"].as_f64().unwrap());
    for r in &lines {
        assert!(r["episode_id"].is_u64() && r["actions"].is_array(), "{r}");
        assert_eq!(r["steps"], r["actions"].as_array().unwrap().len());
        // The expert walks its own path to the end.
        let far = &r["furthest_expert_step"];
        assert!(far[1].as_u64().unwrap() > 0 && far[0] == far[1], "{r}");
    }
    // The oracle needs a model, and one whose policy reads progress.
    let err = pthink_err(&["eval", "--agent", "expert", "--oracle-progress"]);
    assert!(
        err.contains("--oracle-progress needs --agent model:DIR"),
        "{err}"
    );
    let m = dir.path().join("tiny");
    init_tiny_int8(m.to_str().unwrap());
    let agent = format!("model:{}", m.display());
    let oracle = dir.path().join("oracle.jsonl");
    let o = json(&pthink(&[
        "eval",
        "--agent",
        &agent,
        "--episodes",
        "2",
        "--json",
        "--oracle-progress",
        "--records",
        oracle.to_str().unwrap(),
    ]));
    assert!(o["agent"].as_str().unwrap().ends_with("+oracle"), "{o}");
    assert_eq!(std::fs::read_to_string(&oracle).unwrap().lines().count(), 2);
}
