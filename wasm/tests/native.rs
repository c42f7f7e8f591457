//! The same episode logic natively, with the error messages the browser shows.

mod common;

use common::tiny_model;
use pthink_wasm::{load_agent, load_split, summary_of, Navigator};
use std::sync::Arc;

#[test]
fn errors_name_what_was_wrong() {
    let e = load_split("val_nowhere", 1).err().unwrap().to_string();
    assert!(e.contains("val_nowhere"), "{e}");
    let e = load_split("val_unseen", 0).err().unwrap().to_string();
    assert!(e.contains("at least 1"), "{e}");
    let e = summary_of("[1]").err().unwrap().to_string();
    assert!(e.contains("metrics"), "{e}");

    let ds = load_split("val_unseen", 1).unwrap();
    let f = tiny_model([ds.episodes[0].instruction_text.as_str()], 1);
    let (config, t, prm, pg) = (&f.config, &f.tokenizer, &f.prm, &f.pgvla);
    let e = load_agent(config, t, b"garbage", pg, "int8")
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("prm.int8.safetensors"), "{e}");
    let e = load_agent(b"{}", t, prm, pg, "int8")
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("config.json"), "{e}");
    let e = load_agent(config, t, prm, pg, "int4")
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("int4"), "{e}");

    let agent = Arc::new(load_agent(config, t, prm, pg, "int8").unwrap());
    let e = Navigator::new(&agent, &ds, 3).err().unwrap().to_string();
    assert!(e.contains("index 3") && e.contains("1 episodes"), "{e}");
}

#[test]
fn a_navigator_plays_to_the_end_and_refuses_more() {
    let ds = load_split("val_unseen", 1).unwrap();
    let f = tiny_model([ds.episodes[0].instruction_text.as_str()], 3);
    let agent = Arc::new(load_agent(&f.config, &f.tokenizer, &f.prm, &f.pgvla, "int8").unwrap());
    let mut nav = Navigator::new(&agent, &ds, 0).unwrap();
    let mut calls = 0;
    while !nav.done() {
        let c = nav.step().unwrap();
        calls += 1;
        assert_eq!(c.call, calls);
        assert!(c.prefix_end <= nav.instruction().encode_utf16().count());
    }
    let m = nav.metrics();
    assert!(m.called_stop || m.steps == 500);
    let e = nav.step().err().unwrap().to_string();
    assert!(e.contains("episode is over"), "{e}");
}
