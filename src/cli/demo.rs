//! `pthink demo`: the bundled agent on val_unseen, with an HTML report.

use super::bundled_model;
use super::eval::{evaluate, evaluate_with, policy, print_table};
use super::sim::render_episode;
use crate::{AgentKind, DemoArgs};
use anyhow::{Context, Result};
use pthink_runtime::Agent;
use pthink_sim::map::{top_down, Image};
use pthink_sim::{Camera, Dataset, Episode, Split};
use pthink_trainer::eval::AgentPolicy;
use std::path::Path;
use std::sync::Arc;

/// Plays one episode with the agent, recording the frame and the progress at each call.
pub(crate) fn demo_episode(
    agent: &Arc<Agent>,
    ds: &Dataset,
    ep: &Episode,
    out: &Path,
) -> Result<(String, pthink_sim::EpisodeMetrics)> {
    let world = ds.world(ep)?;
    let size = agent.image_size() as u32;
    let mut env = pthink_sim::Env::new(world.clone(), ep, Camera::square(size));
    let mut episode = agent.start(&ep.instruction_text)?;
    let mut rows = String::new();
    let mut k = 0;
    let shot = |env: &pthink_sim::Env| -> Image {
        let r = pthink_sim::Renderer::new(env.world(), Camera::square(96));
        Image::from_frame(&r.render(env.world(), &env.pose()))
    };
    while !env.done() {
        let f = env.observe();
        let o = episode.step(&f.data, f.width as usize, f.height as usize)?;
        if k < 40 {
            let name = format!("{}_{}_step{k:03}.png", ds.split, ep.episode_id);
            std::fs::write(out.join(&name), shot(&env).to_png()?)
                .with_context(|| format!("writing {name}"))?;
            let acts: Vec<&str> = o.actions.iter().map(|a| a.name.as_str()).collect();
            rows.push_str(&format!(
                "<tr><td>{k}</td><td><img src=\"{name}\"></td><td>{}</td><td>{}</td></tr>",
                html_escape(&o.progress.text),
                acts.join(", ")
            ));
        }
        k += 1;
        pthink_bridge::execute(&mut env, &o)?;
    }
    let m = env.metrics();
    let overlay = env.overlay();
    let map = format!("{}_{}_map.png", ds.split, ep.episode_id);
    std::fs::write(out.join(&map), top_down(&world, &overlay).to_png()?)
        .with_context(|| format!("writing {map}"))?;
    let html = format!(
        "<h2>episode {} - {}</h2><p>{}</p><p>NE {:.2} m, SPL {:.2}, {} actions, {k} calls</p><img src=\"{map}\" style=\"max-width:600px\"><table border=1 cellpadding=4><tr><th>call</th><th>frame</th><th>progress (PRM)</th><th>executed</th></tr>{rows}</table>",
        ep.episode_id,
        if m.success { "success" } else { "failure" },
        html_escape(&ep.instruction_text),
        m.ne,
        m.spl,
        m.steps
    );
    Ok((html, m))
}

pub(crate) fn demo_model(args: &DemoArgs, dir: &Path) -> Result<()> {
    let split = Split::ValUnseen;
    let agent = Arc::new(
        Agent::load_on(dir, args.load.precision, &args.load.device.device)
            .with_context(|| format!("loading the model in {}", dir.display()))?,
    );
    let ds = Dataset::standard(split, args.episodes)?;
    let t0 = std::time::Instant::now();
    let ev = evaluate_with(
        &ds,
        &mut AgentPolicy::new(agent.clone()),
        Some(args.episodes),
        &format!("Progress-Think ({}) on {split}", dir.display()),
        Camera::square(agent.image_size() as u32),
    )?;
    let secs = t0.elapsed().as_secs_f64() / ev.summary.episodes.max(1) as f64;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let s = &ev.summary;
    let mut html = format!(
        "<!doctype html><meta charset=utf-8><title>pthink demo</title><body style=\"font-family:sans-serif\"><h1>pthink: Progress-Think ({}, {}) on {split}</h1><p>{} episodes: NE {:.2} m, OSR {:.1}, SR {:.1}, SPL {:.1}; {secs:.2} s per episode on this machine.</p>",
        dir.display(),
        args.load.precision,
        s.episodes,
        s.ne,
        s.osr,
        s.sr,
        s.spl
    );
    // The PRM's progress against the truth on the expert paths of the first episodes.
    if agent.config.use_progress && agent.config.progress == pthink_runtime::ProgressKind::Text {
        let n = pthink_trainer::eval::PLOTTED_EPISODES;
        let al = pthink_trainer::eval::alignment(&agent, split, n)?;
        if !al.examples.is_empty() {
            // The plot needs a system font; without one the numbers are still reported.
            let img =
                match pthink_trainer::plots::progress_curve(&al, &args.out.join("progress.png")) {
                    Ok(()) => "<img src=\"progress.png\" style=\"max-width:800px\">".to_string(),
                    Err(e) => format!("<p>(no plot: {})</p>", html_escape(&e.to_string())),
                };
            html.push_str(&format!(
                "<h2>Progress against the truth</h2><p>The PRM's progress k_hat (instruction tokens done) and the simulator's k_true along the expert paths of the first {n} episodes: the prefix ends inside the sub-instruction being carried out at {:.1}% of {} decision points, Spearman {:.2}, mean |k_hat - k_true| {:.1} tokens. On the same points, guesses that see no frame: a step counter (the step over the mean path length) {:.1}%, a clock that knows the path's length {:.1}%.</p>{img}",
                al.inside_share, al.samples, al.spearman, al.mean_abs_error_tokens,
                al.step_index.inside_share, al.clock.inside_share
            ));
        }
    }
    // A few episodes in detail: the first successes and failures.
    let mut shown = 0;
    for want in [true, false] {
        for (rec, ep) in ev.records.iter().zip(&ds.episodes) {
            if rec.metrics.success == want && shown < if want { 2 } else { 4 } {
                let (h, _) = demo_episode(&agent, &ds, ep, &args.out)?;
                html.push_str(&h);
                shown += 1;
            }
        }
    }
    let report = args.out.join("index.html");
    std::fs::write(&report, html).with_context(|| format!("writing {}", report.display()))?;
    if args.json {
        let mut v = serde_json::to_value(s)?;
        v["seconds_per_episode"] = secs.into();
        println!(
            "{}",
            serde_json::json!({"split": split.name(), "model": dir, "precision": args.load.precision.name(), "summary": v, "report": report})
        );
    } else {
        print_table(&[(format!("progress-think ({})", dir.display()), s)], split);
        println!("{secs:.2} s per episode");
        println!("report: {}", report.display());
    }
    Ok(())
}

pub(crate) fn demo(args: DemoArgs) -> Result<()> {
    if let Some(dir) = args.load.model.clone().or_else(bundled_model) {
        return demo_model(&args, &dir);
    }
    eprintln!("no trained model found (models/small); showing the expert and a random agent");
    let split = Split::ValUnseen;
    let ds = Dataset::standard(split, args.episodes)?;
    let mut rows = Vec::new();
    for kind in [AgentKind::Expert, AgentKind::Random] {
        let name = match kind {
            AgentKind::Expert => "expert",
            AgentKind::Random => "random",
            AgentKind::Forward => "forward",
        };
        let t0 = std::time::Instant::now();
        let ev = evaluate(
            &ds,
            policy(kind, 0).as_mut(),
            Some(args.episodes),
            &format!("{name} on {split}"),
        )?;
        rows.push((name.to_string(), ev.summary, t0.elapsed().as_secs_f64()));
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let mut html = String::from("<!doctype html><meta charset=utf-8><title>pthink demo</title><body style=\"font-family:sans-serif\"><h1>pthink: expert on val_unseen</h1>");
    for ep in ds.episodes.iter().take(3) {
        let files = render_episode(&ds, ep, &args.out, 128, 8, None)?;
        html.push_str(&format!(
            "<h2>episode {}</h2><p>{}</p><img src=\"{}\"><br><img src=\"{}\" style=\"max-width:600px\">",
            ep.episode_id,
            html_escape(&ep.instruction_text),
            files[0].file_name().map(|f| f.to_string_lossy().into_owned()).unwrap_or_default(),
            files[1].file_name().map(|f| f.to_string_lossy().into_owned()).unwrap_or_default(),
        ));
    }
    let report = args.out.join("index.html");
    std::fs::write(&report, html).with_context(|| format!("writing {}", report.display()))?;
    if args.json {
        let v: Vec<serde_json::Value> = rows
            .iter()
            .map(|(n, s, t)| {
                let mut v = serde_json::to_value(s).unwrap_or_default();
                v["agent"] = n.as_str().into();
                v["seconds_per_episode"] = (t / s.episodes.max(1) as f64).into();
                v
            })
            .collect();
        println!(
            "{}",
            serde_json::json!({"split": split.name(), "agents": v, "report": report})
        );
    } else {
        print_table(
            &rows
                .iter()
                .map(|(n, s, _)| (n.clone(), s))
                .collect::<Vec<_>>(),
            split,
        );
        println!("report: {}", report.display());
    }
    Ok(())
}

pub(crate) fn html_escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}
