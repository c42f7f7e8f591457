//! The bindings under Node (wasm-bindgen-test): a tiny agent made here from seeded random
//! weights is loaded from bytes, exactly as the browser loads fetched files, and plays a
//! val_unseen episode to its end. Run with `bash wasm/test.sh`.
#![cfg(target_arch = "wasm32")]

mod common;

use common::tiny_model;
use pthink_wasm::{summarize, Navigation, WebAgent, WebSim};
use serde_json::Value;
use wasm_bindgen_test::wasm_bindgen_test;

fn episodes(sim: &WebSim) -> Vec<Value> {
    serde_json::from_str::<Vec<Value>>(&sim.episodes().unwrap()).unwrap()
}

#[wasm_bindgen_test]
fn a_tiny_agent_loaded_from_bytes_plays_an_episode_to_its_end() {
    let sim = WebSim::new("val_unseen", 2).unwrap();
    assert_eq!(sim.len(), 2);
    let list = episodes(&sim);
    let texts: Vec<String> = list
        .iter()
        .map(|e| e["instruction"].as_str().unwrap().to_string())
        .collect();
    let f = tiny_model(texts.iter().map(String::as_str), 1);
    let agent = WebAgent::new(&f.config, &f.tokenizer, &f.prm, &f.pgvla, "int8").unwrap();
    let info: Value = serde_json::from_str(&agent.describe()).unwrap();
    assert_eq!(info["precision"], "int8");
    assert_eq!(info["preset"], "tiny");

    let mut nav = Navigation::new(&sim, 0, &agent).unwrap();
    assert_eq!(nav.instruction(), texts[0]);
    let side = nav.frame_size() as usize;
    assert_eq!(side, agent.image_size());
    assert_eq!(nav.frame_rgba().len(), side * side * 4);

    let mut calls = 0;
    let mut last: Value = Value::Null;
    while !nav.done() {
        last = serde_json::from_str(&nav.step().unwrap()).unwrap();
        calls += 1;
        assert_eq!(last["call"], calls);
        assert_eq!(last["chunk"].as_array().unwrap().len(), 3);
        let executed = last["executed"].as_array().unwrap();
        assert!((1..=3).contains(&executed.len()), "{last}");
        assert!(last["timings"]["total_ms"].as_f64().unwrap() >= 0.0);
        assert!(calls <= 500, "the episode never ended");
    }
    assert_eq!(last["done"], true);
    // The episode ended by a stop or by the 500-action cap.
    let metrics: Value = serde_json::from_str(&nav.metrics().unwrap()).unwrap();
    let steps = metrics["steps"].as_u64().unwrap();
    assert_eq!(steps, last["steps"].as_u64().unwrap());
    assert!(metrics["called_stop"] == true || steps == 500, "{metrics}");
    assert!(metrics["ne"].as_f64().unwrap() >= 0.0);

    let map = nav.map_rgba();
    assert!(nav.map_width() > 0 && nav.map_height() > 0);
    assert_eq!(map.len(), nav.map_width() * nav.map_height() * 4);

    let s: Value =
        serde_json::from_str(&summarize(&format!("[{}]", nav.metrics().unwrap())).unwrap())
            .unwrap();
    assert_eq!(s["episodes"], 1);
    assert!(s["SR"] == 0.0 || s["SR"] == 100.0);

    // Stepping a finished episode is an error, not a panic.
    assert!(nav.step().is_err());
}

#[wasm_bindgen_test]
fn bad_bytes_and_bad_names_are_errors() {
    let sim = WebSim::new("val_unseen", 1).unwrap();
    let texts: Vec<String> = episodes(&sim)
        .iter()
        .map(|e| e["instruction"].as_str().unwrap().to_string())
        .collect();
    let f = tiny_model(texts.iter().map(String::as_str), 1);
    assert!(WebAgent::new(b"{", &f.tokenizer, &f.prm, &f.pgvla, "int8").is_err());
    assert!(WebAgent::new(
        &f.config,
        &f.tokenizer,
        b"not safetensors",
        &f.pgvla,
        "int8"
    )
    .is_err());
    assert!(WebAgent::new(&f.config, &f.tokenizer, &f.prm, &f.pgvla, "int4").is_err());
    assert!(WebSim::new("val_nowhere", 1).is_err());
    assert!(WebSim::new("val_unseen", 0).is_err());
    let agent = WebAgent::new(&f.config, &f.tokenizer, &f.prm, &f.pgvla, "int8").unwrap();
    assert!(Navigation::new(&sim, 5, &agent).is_err());
    assert!(summarize("not json").is_err());
}
