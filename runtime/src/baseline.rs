//! A NaVILA-style baseline built from the runtime's own parts, for the benchmarks: one VLA
//! (no separate progress module), NaVILA's history (7 uniformly sampled past frames plus the
//! current one, every frame re-encoded and the whole prompt re-prefilled at every call), and
//! free-text action output ("the next action is move forward 75 cm"), parsed as NaVILA's
//! regular expression does, one action per call.

use crate::config::{HistoryMode, VlmConfig};
use crate::decode::argmax;
use crate::error::Result;
use crate::history::history_frames;
use crate::model::{Mode, Piece, Vlm};
use crate::tokenizer::Tokenizer;
use candle_core::{Device, Tensor};
use web_time::Instant;

/// Words the baseline's answers use (its tokenizer must hold them).
pub const ANSWER_WORDS: &str =
    "the next action is move forward 25 50 75 cm turn left right 15 30 45 degree degrees stop";

/// NaVILA's answer for an action name, e.g. `forward_75` -> "the next action is move forward 75 cm".
pub fn answer_text(action: &str) -> String {
    if let Some(d) = action.strip_prefix("forward_") {
        format!("the next action is move forward {d} cm")
    } else if let Some(d) = action.strip_prefix("left_") {
        format!("the next action is turn left {d} degrees")
    } else if let Some(d) = action.strip_prefix("right_") {
        format!("the next action is turn right {d} degrees")
    } else {
        "the next action is stop".to_string()
    }
}

/// Parses free text as NaVILA does (`move forward N cm` / `turn left|right N degree(s)` /
/// `stop`), snapping N to our action set; `None` when nothing matches.
pub fn parse_answer(text: &str) -> Option<&'static str> {
    let words: Vec<String> = text
        .to_lowercase()
        .split_whitespace()
        .map(|w| w.to_string())
        .collect();
    let num = |i: usize| words.get(i).and_then(|w| w.parse::<f32>().ok());
    for i in 0..words.len() {
        match (words[i].as_str(), words.get(i + 1).map(|s| s.as_str())) {
            ("move", Some("forward")) => {
                let n = num(i + 2)?;
                return Some(match n {
                    n if n < 37.5 => "forward_25",
                    n if n < 62.5 => "forward_50",
                    _ => "forward_75",
                });
            }
            ("turn", Some(dir @ ("left" | "right"))) => {
                let n = num(i + 2)?;
                let k = if n < 22.5 {
                    15
                } else if n < 37.5 {
                    30
                } else {
                    45
                };
                return Some(match (dir, k) {
                    ("left", 15) => "left_15",
                    ("left", 30) => "left_30",
                    ("left", _) => "left_45",
                    (_, 15) => "right_15",
                    (_, 30) => "right_30",
                    _ => "right_45",
                });
            }
            ("stop", _) => return Some("stop"),
            _ => {}
        }
    }
    None
}

/// Timing of one baseline call.
#[derive(Clone, Debug, Default)]
pub struct BaselineTimings {
    pub vision_ms: f64,
    pub prefill_ms: f64,
    pub decode_ms: f64,
    pub total_ms: f64,
    /// Tokens prefilled at this call.
    pub prefill_tokens: usize,
}

pub struct Baseline {
    pub vlm: Vlm,
    pub tokenizer: Tokenizer,
    pub config: VlmConfig,
    /// Frames per call (NaVILA: 8).
    pub frames: usize,
    /// Tokens generated per call (the length of NaVILA's answer).
    pub answer_tokens: usize,
}

pub struct BaselineEpisode {
    prefix: Vec<u32>,
    pixels: Vec<Tensor>,
}

impl Baseline {
    pub fn new(vlm: Vlm, tokenizer: Tokenizer, config: VlmConfig) -> Result<Baseline> {
        let answer_tokens = tokenizer.encode(&answer_text("forward_75"))?.len();
        Ok(Baseline {
            vlm,
            tokenizer,
            config,
            frames: 8,
            answer_tokens,
        })
    }

    pub fn start(&self, instruction: &str) -> Result<BaselineEpisode> {
        let prefix = crate::prompt::prefix(
            &self.tokenizer.special,
            &self.tokenizer.encode(instruction)?,
        );
        Ok(BaselineEpisode {
            prefix,
            pixels: Vec::new(),
        })
    }

    /// One call: re-encodes the sampled frames, re-prefills everything, generates the answer
    /// greedily (`answer_tokens` tokens: random weights never stop by themselves) and parses it.
    pub fn step(
        &self,
        ep: &mut BaselineEpisode,
        rgb: &[u8],
        width: usize,
        height: usize,
    ) -> Result<(Option<&'static str>, BaselineTimings)> {
        let t0 = Instant::now();
        let size = self.config.vision.image_size;
        ep.pixels
            .push(crate::agent::preprocess(rgb, width, height, size)?);
        let n = ep.pixels.len();
        let hist = history_frames(HistoryMode::Sampled, n, self.frames);
        let black = Tensor::full(-1f32, (1, 3, size, size), &Device::Cpu)?;
        let batch: Vec<&Tensor> = hist
            .iter()
            .map(|f| f.map(|i| &ep.pixels[i]).unwrap_or(&black))
            .collect();
        let px = Tensor::cat(&batch, 0)?;
        let feats = self.vlm.encode_frames(&px, Mode::Infer)?;
        let t_vision = t0.elapsed();
        let frames: Vec<Tensor> = (0..hist.len())
            .map(|i| feats.get(i))
            .collect::<candle_core::Result<_>>()?;
        let image = [self.tokenizer.special.image];
        let mut pieces = vec![Piece::Tokens(&ep.prefix)];
        for f in &frames {
            pieces.push(Piece::Tokens(&image));
            pieces.push(Piece::Frame(f));
        }
        let mut cache = crate::cache::KvCache::on(
            &self.config.llm,
            64 + ep.prefix.len()
                + frames.len() * (self.config.tokens_per_frame() + 1)
                + self.answer_tokens,
            self.vlm.device(),
        )?;
        let h = self.vlm.forward(&pieces, Some(&mut cache), Mode::Infer)?;
        let prefill_tokens = cache.len();
        let t_prefill = t0.elapsed();
        let mut out = Vec::new();
        let mut last = h;
        for _ in 0..self.answer_tokens {
            let t = last.dim(1)?;
            let logits: Vec<f32> = self
                .vlm
                .logits(&last.narrow(1, t - 1, 1)?)?
                .flatten_all()?
                .to_vec1()?;
            let tok = argmax(&logits) as u32;
            out.push(tok);
            last = self
                .vlm
                .forward(&[Piece::Tokens(&[tok])], Some(&mut cache), Mode::Infer)?;
        }
        let text = self.tokenizer.decode(&out)?;
        let t_all = t0.elapsed();
        let ms = |d: std::time::Duration| d.as_secs_f64() * 1e3;
        Ok((
            parse_answer(&text),
            BaselineTimings {
                vision_ms: ms(t_vision),
                prefill_ms: ms(t_prefill - t_vision),
                decode_ms: ms(t_all - t_prefill),
                total_ms: ms(t_all),
                prefill_tokens,
            },
        ))
    }
}

/// The baseline's shape for a preset: our ViT, and a decoder sized so that the one VLA has
/// about twice the parameters of our PRM and PG-VLA together (the paper's 8B against 2B + 2B).
/// nvila-2b maps to a Llama-3-8B-shaped decoder, as NaVILA uses.
pub fn baseline_config(ours: &VlmConfig, preset: &str) -> VlmConfig {
    let mut cfg = ours.clone();
    if preset == "nvila-2b" {
        cfg.llm.hidden_size = 4096;
        cfg.llm.num_hidden_layers = 32;
        cfg.llm.num_attention_heads = 32;
        cfg.llm.num_key_value_heads = 8;
        cfg.llm.intermediate_size = 14336;
        cfg.llm.qkv_bias = false;
        cfg.llm.rope_theta = 500_000.0;
        return cfg;
    }
    let target = 4 * crate::weights::parameter_count(ours);
    let head = ours.llm.hidden_size / ours.llm.num_attention_heads;
    let mut best = (usize::MAX, cfg.clone());
    for heads in 1..=64 {
        let mut c = ours.clone();
        c.llm.num_attention_heads = heads;
        c.llm.num_key_value_heads = if heads % 2 == 0 { heads / 2 } else { heads };
        c.llm.hidden_size = heads * head;
        c.llm.intermediate_size = 3 * c.llm.hidden_size;
        let p = crate::weights::parameter_count(&c);
        let d = p.abs_diff(target);
        if d < best.0 {
            best = (d, c);
        }
    }
    best.1
}
