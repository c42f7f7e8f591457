//! pthink-wasm: Progress-Think in the browser. The runtime's [`Agent`] (weights and tokenizer
//! from fetched bytes, int8 by default in the demo) and the simulator's splits, exposed to
//! JavaScript through wasm-bindgen. Built single-threaded with simd128 (`wasm/build.sh`).
//!
//! Values cross the boundary as byte arrays (frames, maps as RGBA) and JSON strings (calls,
//! metrics), so the JavaScript side needs no generated types beyond the classes here.

mod navigation;

pub use navigation::{prefix_highlight, rgba, Call, Navigator};

use pthink_runtime::{Agent, Precision, RuntimeError};
use pthink_runtime::{ModelDir, Module};
use pthink_sim::{Dataset, EpisodeMetrics, SimError, Split, Summary};
use serde::Serialize;
use std::sync::Arc;
use wasm_bindgen::prelude::*;

/// Everything the bindings can fail with; JavaScript sees the message as an `Error`.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Runtime(#[from] RuntimeError),
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error("{0}")]
    Invalid(String),
    #[error(transparent)]
    Bridge(#[from] pthink_bridge::BridgeError),
    #[error("{what}: {message}")]
    Json { what: String, message: String },
}

fn js(e: Error) -> JsError {
    JsError::new(&e.to_string())
}

fn to_json<T: Serialize>(what: &str, v: &T) -> Result<String, Error> {
    serde_json::to_string(v).map_err(|e| Error::Json {
        what: what.into(),
        message: e.to_string(),
    })
}

/// Builds an agent from the contents of a model directory's files.
pub fn load_agent(
    config: &[u8],
    tokenizer: &[u8],
    prm: &[u8],
    pgvla: &[u8],
    precision: &str,
) -> Result<Agent, Error> {
    let p: Precision = precision.parse()?;
    Ok(Agent::from_bytes(
        (ModelDir::CONFIG, config),
        (ModelDir::TOKENIZER, tokenizer),
        (&ModelDir::weights_name(Module::Prm, p), prm),
        (&ModelDir::weights_name(Module::PgVla, p), pgvla),
        p,
    )?)
}

/// The first `episodes` episodes of a split of the default data set (the same episodes
/// `pthink demo --episodes N` plays).
pub fn load_split(split: &str, episodes: usize) -> Result<Dataset, Error> {
    let s: Split = split.parse()?;
    if episodes == 0 {
        return Err(Error::Invalid("episodes must be at least 1".into()));
    }
    Ok(Dataset::standard(s, episodes)?)
}

/// One line of the episode picker.
#[derive(Serialize)]
struct EpisodeInfo<'a> {
    index: usize,
    episode_id: u64,
    instruction: &'a str,
    geodesic_distance: f32,
}

/// Means of a JSON array of per-episode metrics (as `Navigation.metrics()` returns them).
pub fn summary_of(metrics: &str) -> Result<Summary, Error> {
    let ms: Vec<EpisodeMetrics> = serde_json::from_str(metrics).map_err(|e| Error::Json {
        what: "metrics (a JSON array of Navigation.metrics() objects)".into(),
        message: e.to_string(),
    })?;
    Ok(Summary::of(&ms))
}

/// A loaded Progress-Think agent (PRM + PG-VLA + tokenizer).
#[wasm_bindgen]
pub struct WebAgent {
    agent: Arc<Agent>,
}

#[wasm_bindgen]
impl WebAgent {
    /// `config.json`, `tokenizer.json`, `prm.<p>.safetensors`, `pgvla.<p>.safetensors`;
    /// `precision` is "int8", "f16" or "f32" (int8 is what the browser should use: f16
    /// matmuls are scalar on wasm32).
    #[wasm_bindgen(constructor)]
    pub fn new(
        config: &[u8],
        tokenizer: &[u8],
        prm: &[u8],
        pgvla: &[u8],
        precision: &str,
    ) -> Result<WebAgent, JsError> {
        let agent = load_agent(config, tokenizer, prm, pgvla, precision).map_err(js)?;
        Ok(WebAgent {
            agent: Arc::new(agent),
        })
    }

    /// Side of the square frames the agent takes.
    #[wasm_bindgen(js_name = imageSize)]
    pub fn image_size(&self) -> usize {
        self.agent.image_size()
    }

    /// JSON: preset, precision, image size, chunk length, actions executed per call.
    pub fn describe(&self) -> String {
        let a = &self.agent;
        serde_json::json!({
            "preset": a.config.preset,
            "precision": a.precision.name(),
            "image_size": a.image_size(),
            "chunk": a.config.chunk,
            "executed": a.options.executed,
        })
        .to_string()
    }
}

/// The episodes of one split, generated in the browser from the sim's seeds.
#[wasm_bindgen]
pub struct WebSim {
    dataset: Dataset,
}

#[wasm_bindgen]
impl WebSim {
    /// `split`: "val_unseen", "rxr_val_unseen", "val_seen" or "train"; its first `episodes`.
    #[wasm_bindgen(constructor)]
    pub fn new(split: &str, episodes: usize) -> Result<WebSim, JsError> {
        Ok(WebSim {
            dataset: load_split(split, episodes).map_err(js)?,
        })
    }

    pub fn len(&self) -> usize {
        self.dataset.episodes.len()
    }

    #[wasm_bindgen(js_name = isEmpty)]
    pub fn is_empty(&self) -> bool {
        self.dataset.episodes.is_empty()
    }

    /// JSON array of {index, episode_id, instruction, geodesic_distance}.
    pub fn episodes(&self) -> Result<String, JsError> {
        let list: Vec<EpisodeInfo> = self
            .dataset
            .episodes
            .iter()
            .enumerate()
            .map(|(index, e)| EpisodeInfo {
                index,
                episode_id: e.episode_id,
                instruction: &e.instruction_text,
                geodesic_distance: e.geodesic_distance,
            })
            .collect();
        to_json("episodes", &list).map_err(js)
    }
}

/// One episode being navigated by the agent.
#[wasm_bindgen]
pub struct Navigation {
    inner: Navigator,
    map_size: (usize, usize),
}

#[wasm_bindgen]
impl Navigation {
    /// Starts episode `index` of `sim` with `agent`.
    #[wasm_bindgen(constructor)]
    pub fn new(sim: &WebSim, index: usize, agent: &WebAgent) -> Result<Navigation, JsError> {
        Ok(Navigation {
            inner: Navigator::new(&agent.agent, &sim.dataset, index).map_err(js)?,
            map_size: (0, 0),
        })
    }

    pub fn instruction(&self) -> String {
        self.inner.instruction().to_string()
    }

    pub fn done(&self) -> bool {
        self.inner.done()
    }

    /// One agent call (PRM, then PG-VLA) on the current view; executes the chunk's first
    /// actions. Returns the call as JSON (see `Call`).
    pub fn step(&mut self) -> Result<String, JsError> {
        let call = self.inner.step().map_err(js)?;
        to_json("call", &call).map_err(js)
    }

    /// The current egocentric view as RGBA (`frameSize` x `frameSize`).
    #[wasm_bindgen(js_name = frameRgba)]
    pub fn frame_rgba(&self) -> Vec<u8> {
        rgba(&self.inner.view().data)
    }

    #[wasm_bindgen(js_name = frameSize)]
    pub fn frame_size(&self) -> u32 {
        self.inner.view().width
    }

    /// The top-down map as RGBA; its size is `mapWidth` x `mapHeight` afterwards.
    #[wasm_bindgen(js_name = mapRgba)]
    pub fn map_rgba(&mut self) -> Vec<u8> {
        let m = self.inner.map();
        self.map_size = (m.width, m.height);
        rgba(&m.data)
    }

    #[wasm_bindgen(js_name = mapWidth)]
    pub fn map_width(&self) -> usize {
        self.map_size.0
    }

    #[wasm_bindgen(js_name = mapHeight)]
    pub fn map_height(&self) -> usize {
        self.map_size.1
    }

    /// The VLN-CE metrics of the episode so far, as JSON.
    pub fn metrics(&self) -> Result<String, JsError> {
        to_json("metrics", &self.inner.metrics()).map_err(js)
    }
}

/// Means (NE, OSR, SR, SPL, ...) of a JSON array of `Navigation.metrics()` objects.
#[wasm_bindgen]
pub fn summarize(metrics: &str) -> Result<String, JsError> {
    let s = summary_of(metrics).map_err(js)?;
    to_json("summary", &s).map_err(js)
}

/// The crate version, for the demo's footer.
#[wasm_bindgen]
pub fn version() -> String {
    env!("CARGO_PKG_VERSION").to_string()
}
