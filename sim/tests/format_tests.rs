//! Files in the R2R-CE layout: round trips and the errors malformed files give.

use pthink_sim::format::{
    decode_episodes, decode_ground_truth, decode_scene, encode_scene, encode_split,
};
use pthink_sim::fs::{load_split, split_files, write_split};
use pthink_sim::{Dataset, DatasetConfig, SimError, Split};
use serde_json::{json, Value};
use std::io::{Read, Write};

fn small() -> Dataset {
    let cfg = DatasetConfig {
        val_unseen_episodes: 6,
        ..DatasetConfig::default()
    };
    Dataset::generate(Split::ValUnseen, &cfg).unwrap()
}

fn gz(v: &Value) -> Vec<u8> {
    let mut e = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
    e.write_all(v.to_string().as_bytes()).unwrap();
    e.finish().unwrap()
}

fn ungz(b: &[u8]) -> Value {
    let mut s = String::new();
    flate2::read::GzDecoder::new(b)
        .read_to_string(&mut s)
        .unwrap();
    serde_json::from_str(&s).unwrap()
}

#[test]
fn split_directory_round_trips() {
    let ds = small();
    let dir = tempfile::tempdir().unwrap();
    let written = write_split(dir.path(), &ds).unwrap();
    assert!(written.iter().all(|p| p.exists()));
    let (eps, gt) = split_files(dir.path(), Split::ValUnseen);
    assert!(eps.ends_with("val_unseen/val_unseen.json.gz"));
    assert!(gt.ends_with("val_unseen/val_unseen_gt.json.gz"));
    let back = load_split(dir.path(), Split::ValUnseen).unwrap();
    assert_eq!(back.episodes.len(), ds.episodes.len());
    for (a, b) in ds.episodes.iter().zip(&back.episodes) {
        assert_eq!(a.episode_id, b.episode_id);
        assert_eq!(a.instruction_tokens, b.instruction_tokens);
        assert_eq!(a.instruction_text, b.instruction_text);
        assert_eq!(
            (a.start.x, a.start.y, a.goal),
            (b.start.x, b.start.y, b.goal)
        );
        assert!(pthink_sim::action::wrap_angle(a.start.heading - b.start.heading).abs() < 1e-5);
        assert_eq!(a.reference_path, b.reference_path);
    }
    assert_eq!(back.ground_truth, ds.ground_truth);
    assert_eq!(back.scenes, ds.scenes);
    // The loaded split plays exactly like the generated one.
    let run = |d: &Dataset| {
        let mut r = pthink_sim::Runner::new(d, pthink_sim::Camera::default());
        r.run(&mut pthink_sim::ExpertPolicy, None, |_| {})
            .unwrap()
            .summary
    };
    assert_eq!(run(&ds), run(&back));
}

#[test]
fn episodes_file_uses_the_r2r_ce_layout() {
    let (eps, _) = encode_split(&small()).unwrap();
    let v = ungz(&eps);
    let e = &v["episodes"][0];
    for key in [
        "episode_id",
        "trajectory_id",
        "scene_id",
        "start_position",
        "start_rotation",
        "goals",
        "reference_path",
        "instruction",
        "info",
    ] {
        assert!(e.get(key).is_some(), "episode lacks {key}");
    }
    assert_eq!(e["start_rotation"].as_array().unwrap().len(), 4);
    assert_eq!(e["goals"][0]["radius"], json!(3.0));
    assert!(e["instruction"]["instruction_tokens"][0].is_u64());
    assert!(v["instruction_vocab"]["word_list"].is_array());
}

fn expect_field(err: SimError, episode: &str, field: &str) {
    let msg = err.to_string();
    match err {
        SimError::Field {
            file,
            episode: e,
            field: f,
            ..
        } => {
            assert_eq!(file, "eps.json.gz", "{msg}");
            assert_eq!(e, episode, "{msg}");
            assert!(
                f.contains(field),
                "field `{f}` should name `{field}`: {msg}"
            );
        }
        other => panic!("expected a field error, got {other}"),
    }
}

#[test]
fn malformed_episode_files_name_the_file_episode_and_field() {
    let (eps, _) = encode_split(&small()).unwrap();
    let good = ungz(&eps);
    let id = good["episodes"][1]["episode_id"]
        .as_u64()
        .unwrap()
        .to_string();
    let with = |f: &dyn Fn(&mut Value)| {
        let mut v = good.clone();
        f(&mut v["episodes"][1]);
        decode_episodes("eps.json.gz", &gz(&v)).unwrap_err()
    };
    expect_field(
        with(&|e| {
            e.as_object_mut().unwrap().remove("goals");
        }),
        &id,
        "goals",
    );
    expect_field(with(&|e| e["goals"] = json!([])), &id, "goals");
    expect_field(
        with(&|e| e["goals"][0]["position"] = json!([1.0, 2.0])),
        &id,
        "goals[0].position",
    );
    expect_field(
        with(&|e| e["goals"][0]["radius"] = json!(-1.0)),
        &id,
        "goals[0].radius",
    );
    expect_field(
        with(&|e| e["start_rotation"] = json!([0.0, 0.0, 0.0, 2.0])),
        &id,
        "start_rotation",
    );
    expect_field(
        with(&|e| e["start_position"] = json!("here")),
        &id,
        "start_position",
    );
    expect_field(
        with(&|e| e["instruction"]["instruction_tokens"] = json!([0, 99999])),
        &id,
        "instruction_tokens[1]",
    );
    expect_field(
        with(&|e| e["instruction"]["instruction_text"] = json!("  ")),
        &id,
        "instruction_text",
    );
    expect_field(
        with(&|e| e["info"]["geodesic_distance"] = json!(1e39)),
        &id,
        "geodesic_distance",
    );
    // An episode without an id is named by its index.
    expect_field(
        with(&|e| {
            e.as_object_mut().unwrap().remove("episode_id");
        }),
        "#1 (index)",
        "episode_id",
    );
    // Duplicate ids.
    let mut v = good.clone();
    v["episodes"][1]["episode_id"] = v["episodes"][0]["episode_id"].clone();
    let first = v["episodes"][0]["episode_id"].to_string();
    expect_field(
        decode_episodes("eps.json.gz", &gz(&v)).unwrap_err(),
        &first,
        "episode_id",
    );
}

#[test]
fn broken_files_give_file_errors() {
    let msg = decode_episodes("a.json.gz", b"{\"episodes\": []}")
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("a.json.gz") && msg.contains("not a gzip file"),
        "{msg}"
    );
    let (eps, _) = encode_split(&small()).unwrap();
    let msg = decode_episodes("a.json.gz", &eps[..eps.len() / 2])
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("a.json.gz") && msg.contains("truncated"),
        "{msg}"
    );
    let mut e = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
    e.write_all(b"{\"episodes\": [").unwrap();
    let msg = decode_episodes("a.json.gz", &e.finish().unwrap())
        .unwrap_err()
        .to_string();
    assert!(msg.contains("invalid JSON"), "{msg}");
    let msg = decode_episodes(
        "a.json.gz",
        &gz(&json!({"instruction_vocab": {"word_list": []}})),
    )
    .unwrap_err()
    .to_string();
    assert!(
        msg.contains("`episodes`") && msg.contains("missing"),
        "{msg}"
    );
    let dir = tempfile::tempdir().unwrap();
    let msg = load_split(dir.path(), Split::Train)
        .unwrap_err()
        .to_string();
    assert!(msg.contains("train.json.gz"), "{msg}");
}

#[test]
fn malformed_ground_truth_and_scenes_are_rejected() {
    let ds = small();
    let (_, gt) = encode_split(&ds).unwrap();
    let good = ungz(&gt);
    let id = ds.episodes[0].episode_id.to_string();
    let mut v = good.clone();
    v.as_object_mut().unwrap().remove(&id);
    let err = decode_ground_truth("gt.json.gz", &gz(&v), &ds.episodes)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("gt.json.gz")
            && err.contains(&format!("episode {id}"))
            && err.contains("no ground truth"),
        "{err}"
    );
    let mut v = good.clone();
    v[&id]["actions"][0] = json!("fly");
    let err = decode_ground_truth("gt.json.gz", &gz(&v), &ds.episodes)
        .unwrap_err()
        .to_string();
    assert!(err.contains("actions[0]") && err.contains("fly"), "{err}");
    let mut v = good.clone();
    v[&id]["sub_instructions"][0]["steps"] = json!([0, 100000]);
    let err = decode_ground_truth("gt.json.gz", &gz(&v), &ds.episodes)
        .unwrap_err()
        .to_string();
    assert!(err.contains("sub_instructions[0]"), "{err}");

    let house = ds.scenes.values().next().unwrap();
    let mut v: Value = ungz(&encode_scene(house).unwrap());
    v["objects"][0]["room"] = json!(99);
    let err = decode_scene("s.json.gz", &gz(&v)).unwrap_err().to_string();
    assert!(
        err.contains("s.json.gz") && err.contains("objects[0]"),
        "{err}"
    );
    let mut v: Value = ungz(&encode_scene(house).unwrap());
    v["rooms"][0]["kind"] = json!("dungeon");
    let err = decode_scene("s.json.gz", &gz(&v)).unwrap_err().to_string();
    assert!(err.contains("rooms[0].kind"), "{err}");
}

#[test]
fn missing_scene_is_an_error_naming_the_path() {
    let ds = small();
    let dir = tempfile::tempdir().unwrap();
    write_split(dir.path(), &ds).unwrap();
    let scene = dir.path().join(&ds.episodes[0].scene_id);
    std::fs::remove_file(&scene).unwrap();
    let msg = load_split(dir.path(), Split::ValUnseen)
        .unwrap_err()
        .to_string();
    assert!(msg.contains(&ds.episodes[0].scene_id), "{msg}");
}

#[test]
fn files_without_pthink_heading_fall_back_to_the_quaternion() {
    let (eps, _) = encode_split(&small()).unwrap();
    let mut v = ungz(&eps);
    let want = decode_episodes("eps.json.gz", &eps).unwrap()[0]
        .start
        .heading;
    v["episodes"][0]["info"]
        .as_object_mut()
        .unwrap()
        .remove("heading");
    let got = decode_episodes("eps.json.gz", &gz(&v)).unwrap()[0]
        .start
        .heading;
    assert!(pthink_sim::action::wrap_angle(got - want).abs() < 1e-5);
    v["episodes"][0]["info"]["heading"] = json!(want + 1.0);
    let id = v["episodes"][0]["episode_id"].to_string();
    expect_field(
        decode_episodes("eps.json.gz", &gz(&v)).unwrap_err(),
        &id,
        "info.heading",
    );
}
