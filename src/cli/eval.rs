//! `pthink eval`: closed-loop evaluation of a built-in agent, a model or a remote server.

use super::{dataset, progress};
use crate::{AgentKind, AgentSpec, EvalArgs};
use anyhow::{bail, Context, Result};
use pthink_runtime::Agent;
use pthink_sim::{
    Camera, Dataset, Episode, Evaluation, ExpertPolicy, ForwardPolicy, Policy, RandomPolicy,
    Runner, Split, Summary,
};
use pthink_trainer::eval::AgentPolicy;
use std::io::Write;
use std::sync::Arc;

pub(crate) fn evaluate(
    ds: &Dataset,
    policy: &mut dyn Policy,
    n: Option<usize>,
    label: &str,
) -> Result<Evaluation> {
    evaluate_with(ds, policy, n, label, Camera::default())
}

pub(crate) fn evaluate_with(
    ds: &Dataset,
    policy: &mut dyn Policy,
    n: Option<usize>,
    label: &str,
    camera: Camera,
) -> Result<Evaluation> {
    let total = n.unwrap_or(ds.episodes.len()).min(ds.episodes.len());
    let bar = progress(total, label);
    let mut runner = Runner::new(ds, camera);
    let ev = runner.run(policy, Some(total), |_| bar.inc(1))?;
    bar.finish_and_clear();
    Ok(ev)
}

pub(crate) fn policy(kind: AgentKind, seed: u64) -> Box<dyn Policy> {
    match kind {
        AgentKind::Expert => Box::new(ExpertPolicy),
        AgentKind::Random => Box::new(RandomPolicy::new(seed)),
        AgentKind::Forward => Box::new(ForwardPolicy),
    }
}

pub(crate) fn eval(args: EvalArgs) -> Result<()> {
    if args.oracle_progress && !matches!(args.agent, Some(AgentSpec::Model(_))) {
        bail!("--oracle-progress needs --agent model:DIR");
    }
    let ds = dataset(args.split, &args.data, args.episodes)?;
    let spec = match (&args.agent, &args.remote) {
        (_, Some(url)) => None.ok_or(url.clone()),
        (Some(a), None) => Ok(a.clone()),
        (None, None) => bail!("give --agent or --remote"),
    };
    let (mut p, name, camera): (Box<dyn Policy>, String, Camera) = match spec {
        Err(url) => {
            let remote = RemotePolicy::connect(&url, args.api_key.clone())?;
            let size = remote.image_size;
            (
                Box::new(remote),
                format!("remote:{url}"),
                Camera::square(size),
            )
        }
        Ok(AgentSpec::Builtin(n)) => {
            let kind = match n {
                "expert" => AgentKind::Expert,
                "random" => AgentKind::Random,
                _ => AgentKind::Forward,
            };
            (
                policy(kind, args.agent_seed),
                n.to_string(),
                Camera::default(),
            )
        }
        Ok(AgentSpec::Model(dir)) => {
            let mut agent = Agent::load_on(&dir, args.precision, &args.device.device)
                .with_context(|| format!("loading the model in {}", dir.display()))?;
            args.step.apply(&mut agent.options);
            let size = agent.image_size() as u32;
            let agent = Arc::new(agent);
            let (policy, name) = if args.oracle_progress {
                if !agent.config.use_progress {
                    bail!(
                        "--oracle-progress: the model in {} reads no progress",
                        dir.display()
                    );
                }
                let truth = Arc::new(ds.ground_truth.clone());
                (
                    AgentPolicy::with_oracle(agent, truth),
                    format!("model:{}+oracle", dir.display()),
                )
            } else {
                (AgentPolicy::new(agent), format!("model:{}", dir.display()))
            };
            (Box::new(policy), name, Camera::square(size))
        }
    };
    let t0 = std::time::Instant::now();
    let ev = evaluate_with(
        &ds,
        p.as_mut(),
        args.episodes,
        &format!("eval {name} on {}", args.split),
        camera,
    )?;
    let secs = t0.elapsed().as_secs_f64();
    if let Some(path) = &args.records {
        write_records(path, &ev)?;
    }
    if args.json {
        let mut v = serde_json::to_value(&ev.summary)?;
        v["agent"] = name.clone().into();
        v["split"] = args.split.name().into();
        v["seconds_per_episode"] = (secs / ev.summary.episodes.max(1) as f64).into();
        println!("{v}");
    } else {
        print_table(&[(name, &ev.summary)], args.split);
    }
    Ok(())
}

/// One JSON line per episode record, written atomically (never a truncated file).
fn write_records(path: &std::path::Path, ev: &Evaluation) -> Result<()> {
    let mut text = String::new();
    for r in &ev.records {
        text.push_str(&serde_json::to_string(r)?);
        text.push('\n');
    }
    pthink_runtime::model_dir::write_atomic(path, text.as_bytes())
        .with_context(|| format!("writing the episode records to {}", path.display()))
}

pub(crate) fn print_table(rows: &[(String, &Summary)], split: Split) {
    let mut out = std::io::stdout().lock();
    let _ = writeln!(out, "{split}");
    let _ = writeln!(
        out,
        "{:<12} {:>8} {:>7} {:>7} {:>7} {:>7} {:>7} {:>8} {:>7}",
        "agent", "episodes", "NE", "OSR", "SR", "SPL", "nDTW", "length", "steps"
    );
    for (name, s) in rows {
        let _ = writeln!(
            out,
            "{:<12} {:>8} {:>7.2} {:>7.1} {:>7.1} {:>7.1} {:>7.1} {:>8.2} {:>7.1}",
            name, s.episodes, s.ne, s.osr, s.sr, s.spl, s.ndtw, s.path_length, s.steps
        );
    }
}

/// Drives a remote `pthink serve` through its HTTP API.
pub(crate) struct RemotePolicy {
    base: String,
    key: Option<String>,
    image_size: u32,
    episode: Option<String>,
    instruction: String,
}

impl RemotePolicy {
    fn connect(url: &str, key: Option<String>) -> Result<RemotePolicy> {
        let base = url.trim_end_matches('/').to_string();
        let mut req = ureq::get(&format!("{base}/v1/model"));
        if let Some(k) = &key {
            req = req.set("authorization", &format!("Bearer {k}"));
        }
        let model: serde_json::Value = req
            .call()
            .map_err(|e| anyhow::anyhow!("GET {base}/v1/model: {e}"))?
            .into_json()?;
        let image_size = model["image_size"]
            .as_u64()
            .ok_or_else(|| anyhow::anyhow!("{base}/v1/model has no image_size"))?
            as u32;
        Ok(RemotePolicy {
            base,
            key,
            image_size,
            episode: None,
            instruction: String::new(),
        })
    }

    fn request(&self, method: &str, path: &str) -> ureq::Request {
        let mut r = ureq::request(method, &format!("{}{path}", self.base));
        if let Some(k) = &self.key {
            r = r.set("authorization", &format!("Bearer {k}"));
        }
        r
    }
}

impl Policy for RemotePolicy {
    fn reset(&mut self, episode: &Episode) -> Result<(), pthink_sim::BoxError> {
        if let Some(id) = self.episode.take() {
            let _ = self.request("DELETE", &format!("/v1/episodes/{id}")).call();
        }
        self.instruction = episode.instruction_text.clone();
        Ok(())
    }

    fn act(
        &mut self,
        obs: &pthink_sim::Observation<'_>,
    ) -> Result<Vec<pthink_sim::Action>, pthink_sim::BoxError> {
        use base64::Engine as _;
        let f = obs.frame();
        let mut body = serde_json::json!({"image": {
            "format": "rgb8", "width": f.width, "height": f.height,
            "data": base64::engine::general_purpose::STANDARD.encode(&f.data),
        }});
        match &self.episode {
            Some(id) => body["episode_id"] = id.clone().into(),
            None => body["instruction"] = self.instruction.clone().into(),
        }
        let resp: serde_json::Value = match self.request("POST", "/act").send_json(body) {
            Ok(r) => r.into_json()?,
            Err(ureq::Error::Status(code, r)) => {
                return Err(
                    format!("POST /act: {code}: {}", r.into_string().unwrap_or_default()).into(),
                )
            }
            Err(e) => return Err(format!("POST /act: {e}").into()),
        };
        self.episode = resp["episode_id"].as_str().map(|s| s.to_string());
        let actions = resp["actions"]
            .as_array()
            .ok_or("POST /act: no actions in the answer")?;
        actions
            .iter()
            .map(|a| {
                let name = a["name"].as_str().unwrap_or("");
                pthink_sim::Action::from_name(name)
                    .ok_or_else(|| format!("unknown action `{name}`").into())
            })
            .collect()
    }
}
