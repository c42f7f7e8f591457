//! Model configurations (serde) and the presets. The LLM part reads an HF Qwen2/Llama
//! `config.json`; the vision part an HF SigLIP vision `config.json`.

use crate::error::{Result, RuntimeError};
use crate::model_dir::Module;
use serde::{Deserialize, Serialize};

/// SigLIP-style vision transformer.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct VitConfig {
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub patch_size: usize,
    pub image_size: usize,
    #[serde(default = "default_ln_eps")]
    pub layer_norm_eps: f64,
    /// Which layer's output feeds the projector, counted like HF `hidden_states`
    /// (-1: the last layer, -2: the one before it, as NVILA). Layers after it are not run.
    #[serde(default = "default_select_layer")]
    pub select_layer: i32,
}

fn default_ln_eps() -> f64 {
    1e-6
}
fn default_select_layer() -> i32 {
    -2
}
fn default_rms_eps() -> f64 {
    1e-6
}
fn default_rope_theta() -> f64 {
    10_000.0
}
fn default_true() -> bool {
    true
}
fn default_max_pos() -> usize {
    4096
}

/// Qwen2-style decoder (reads HF Qwen2 and Llama `config.json` files).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DecoderConfig {
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub num_key_value_heads: usize,
    pub vocab_size: usize,
    #[serde(default = "default_rms_eps")]
    pub rms_norm_eps: f64,
    #[serde(default = "default_rope_theta")]
    pub rope_theta: f64,
    #[serde(default = "default_max_pos")]
    pub max_position_embeddings: usize,
    #[serde(default = "default_true")]
    pub tie_word_embeddings: bool,
    /// q/k/v biases: Qwen2 always has them (its config has no such field); Llama reads
    /// `attention_bias`.
    #[serde(default = "default_true", alias = "attention_bias")]
    pub qkv_bias: bool,
}

/// One NVILA-style module (the PRM or the PG-VLA): ViT, 2x2 projector, decoder.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct VlmConfig {
    pub vision: VitConfig,
    pub llm: DecoderConfig,
    /// A scalar head on the last hidden state (`progress_head.{weight,bias}`), for the
    /// `numeric-progress` variant's PRM, which regresses the completed fraction of the path.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub progress_head: bool,
    /// The projector's patch merge: one image token per m x m patches. 2 is NVILA's 2x2
    /// merge, 1 gives each patch its own token, 4 folds `small128p8`'s 16 x 16 patch grid into
    /// 16 tokens; from 1 to the patch grid's side. Absent from config.json: 2.
    #[serde(default = "default_merge", skip_serializing_if = "is_default_merge")]
    pub merge: usize,
}

fn default_merge() -> usize {
    2
}
fn is_default_merge(m: &usize) -> bool {
    *m == 2
}

impl VlmConfig {
    /// Image tokens per frame after the projector's merge.
    pub fn tokens_per_frame(&self) -> usize {
        let g = self.vision.image_size / self.vision.patch_size;
        g.div_ceil(self.merge) * g.div_ceil(self.merge)
    }

    pub fn validate(&self) -> Result<()> {
        let v = &self.vision;
        let l = &self.llm;
        let layers = v.num_hidden_layers as i32;
        let heads_divide = |hidden: usize, heads: usize| heads > 0 && hidden.is_multiple_of(heads);
        // (holds, field, what is wrong): the first rule that fails is reported.
        let rules = [
            (
                v.hidden_size > 0 && heads_divide(v.hidden_size, v.num_attention_heads),
                "vision.hidden_size",
                format!(
                    "{} is not divisible by {} heads",
                    v.hidden_size, v.num_attention_heads
                ),
            ),
            (
                v.patch_size > 0 && v.image_size.is_multiple_of(v.patch_size),
                "vision.image_size",
                format!(
                    "{} is not a multiple of patch_size {}",
                    v.image_size, v.patch_size
                ),
            ),
            (
                self.merge >= 1 && self.merge <= v.image_size / v.patch_size.max(1),
                "merge",
                format!(
                    "{} is not from 1 to the patch grid's side {}",
                    self.merge,
                    v.image_size / v.patch_size.max(1)
                ),
            ),
            (
                v.select_layer != 0 && (-layers..=layers).contains(&v.select_layer),
                "vision.select_layer",
                format!(
                    "{} is outside -{layers}..={layers} (0 is not allowed)",
                    v.select_layer
                ),
            ),
            (
                heads_divide(l.hidden_size, l.num_attention_heads),
                "llm.hidden_size",
                format!(
                    "{} is not divisible by {} heads",
                    l.hidden_size, l.num_attention_heads
                ),
            ),
            (
                heads_divide(l.num_attention_heads, l.num_key_value_heads),
                "llm.num_key_value_heads",
                format!(
                    "{} does not divide {} heads",
                    l.num_key_value_heads, l.num_attention_heads
                ),
            ),
            (
                (l.hidden_size / l.num_attention_heads.max(1)).is_multiple_of(2),
                "llm.hidden_size",
                "head dimension must be even for RoPE".to_string(),
            ),
            (
                l.vocab_size > 0,
                "llm.vocab_size",
                "must be positive".to_string(),
            ),
        ];
        match rules.into_iter().find(|(holds, _, _)| !holds) {
            Some((_, field, message)) => Err(RuntimeError::Config {
                field: field.to_string(),
                message,
            }),
            None => Ok(()),
        }
    }

    /// Vision layers actually run (those up to `select_layer`).
    pub fn vision_layers_used(&self) -> usize {
        let n = self.vision.num_hidden_layers as i32;
        if self.vision.select_layer < 0 {
            (n + 1 + self.vision.select_layer) as usize
        } else {
            self.vision.select_layer as usize
        }
    }
}

/// How the history of frames is kept (METHOD.md, "History").
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HistoryMode {
    /// pthink's default: the frames of the decision points, appended, at most `window`.
    Streaming,
    /// NaVILA's: 7 past frames sampled uniformly plus the current one, recomputed every call.
    Sampled,
}

/// Agent-level settings, stored in the model directory's `config.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    pub preset: String,
    pub prm: VlmConfig,
    pub pgvla: VlmConfig,
    /// Actions predicted per call (K).
    #[serde(default = "default_k")]
    pub chunk: usize,
    /// History window in frames (W): the PG-VLA's, and the PRM's unless `prm_window` is set.
    #[serde(default = "default_window")]
    pub window: usize,
    /// The PRM's own history window, frames. The paper's PRM reads the whole history
    /// O_t = {o_0..o_t-1} while the policy reads a sampled one; a PRM window longer than the
    /// policy's lets the progress carry what the policy's frames no longer show. `None`: `window`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub prm_window: Option<usize>,
    #[serde(default = "default_mode")]
    pub history: HistoryMode,
    /// Longest progress text the PRM may generate, tokens.
    #[serde(default = "default_max_progress")]
    pub max_progress_tokens: usize,
    /// Longest instruction accepted, tokens.
    #[serde(default = "default_max_instruction")]
    pub max_instruction_tokens: usize,
    /// Whether the PG-VLA prompt carries progress (false for the `no-progress` and
    /// `instruction-reasoning` variants; the PRM is then not run at all).
    #[serde(default = "default_true")]
    pub use_progress: bool,
    /// What the PRM produces: a prefix of the instruction as text (the method), or a
    /// completed fraction from its scalar head, given to the PG-VLA as text ("40 %").
    #[serde(default)]
    pub progress: ProgressKind,
    /// How text progress is decoded (docs/METHOD.md, "Decoding the progress").
    #[serde(default)]
    pub progress_decode: ProgressDecode,
    /// The fixed progress slot: the PG-VLA's suffix skips `max_progress_tokens - m` RoPE
    /// positions before a progress of m tokens, so that `<actions>` and the actions sit at the
    /// same distance from the last frame whatever the progress's length (no tokens are added).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub progress_slot: bool,
}

/// How the PRM's text progress is read out.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ProgressDecode {
    /// Free-running greedy decoding after the progress marker (the paper's).
    #[default]
    Greedy,
    /// The instruction prefix the PRM finds most likely, argmin_k CE_k over k = 1..=L: the
    /// quantity SAPP trains, read from one teacher-forced pass over the instruction.
    Prefix,
}

/// The PRM's kind of output.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ProgressKind {
    #[default]
    Text,
    Numeric,
}

/// The text a numeric progress becomes in the PG-VLA's prompt: the fraction rounded to
/// tens of percent, e.g. "40 %".
pub fn numeric_progress_text(fraction: f32) -> String {
    let f = if fraction.is_finite() {
        fraction.clamp(0.0, 1.0)
    } else {
        0.0
    };
    format!("{} %", ((f * 10.0).round() as u32) * 10)
}

fn default_k() -> usize {
    3
}
/// The history window W of every preset, frames.
pub const DEFAULT_WINDOW: usize = 8;

fn default_window() -> usize {
    DEFAULT_WINDOW
}
fn default_mode() -> HistoryMode {
    HistoryMode::Streaming
}
fn default_max_progress() -> usize {
    96
}
fn default_max_instruction() -> usize {
    192
}

impl ModelConfig {
    pub fn validate(&self) -> Result<()> {
        self.prm.validate()?;
        self.pgvla.validate()?;
        if self.chunk == 0 || self.chunk > 8 {
            return Err(RuntimeError::Config {
                field: "chunk".into(),
                message: format!("{} actions per call is outside 1..=8", self.chunk),
            });
        }
        if self.window < 2 {
            return Err(RuntimeError::Config {
                field: "window".into(),
                message: format!("window {} must be at least 2 frames", self.window),
            });
        }
        if let Some(w) = self.prm_window.filter(|&w| w < 2) {
            return Err(RuntimeError::Config {
                field: "prm_window".into(),
                message: format!("window {w} must be at least 2 frames"),
            });
        }
        if self.progress == ProgressKind::Numeric && !self.prm.progress_head {
            return Err(RuntimeError::Config {
                field: "prm.progress_head".into(),
                message: "numeric progress needs the PRM's scalar head".into(),
            });
        }
        if self.prm.vision.image_size != self.pgvla.vision.image_size {
            return Err(RuntimeError::Config {
                field: "pgvla.vision.image_size".into(),
                message: "the PRM and the PG-VLA must see frames of the same size".into(),
            });
        }
        Ok(())
    }

    /// The history window of `module`, frames.
    pub fn window_of(&self, module: Module) -> usize {
        match module {
            Module::Prm => self.prm_window.unwrap_or(self.window),
            Module::PgVla => self.window,
        }
    }

    /// The architecture of `module`.
    pub fn vlm(&self, module: Module) -> &VlmConfig {
        match module {
            Module::Prm => &self.prm,
            Module::PgVla => &self.pgvla,
        }
    }

    /// The RoPE positions the PG-VLA's suffix skips before a progress of `progress` tokens:
    /// with the fixed slot, what the progress leaves of `max_progress_tokens`; else 0.
    pub fn policy_gap(&self, progress: usize) -> usize {
        if self.progress_slot && self.use_progress {
            self.max_progress_tokens.saturating_sub(progress)
        } else {
            0
        }
    }

    /// The longest sequence a step of `module` can build, tokens.
    pub fn max_sequence(&self, module: Module) -> usize {
        8 + self.max_instruction_tokens
            + self.window_of(module) * (self.vlm(module).tokens_per_frame() + 1)
            + self.max_progress_tokens
            + self.chunk
            + 4
    }
}

/// The presets this machine trains (`pthink pretrain` and `pthink train`): `small` and its
/// variants, which share the trainer's defaults.
pub const SMALL_PRESETS: [&str; 6] = [
    "small",
    "small128",
    "small128w",
    "small64t",
    "small128p8",
    "small256",
];

/// Presets. `vocab_size` is set from the tokenizer at `pthink init`.
pub fn preset(name: &str, vocab_size: usize) -> Result<ModelConfig> {
    let mut vlm = match name {
        // Tests: well under 1M parameters per module.
        "tiny" => VlmConfig {
            vision: VitConfig {
                hidden_size: 32,
                intermediate_size: 64,
                num_hidden_layers: 2,
                num_attention_heads: 2,
                patch_size: 8,
                image_size: 32,
                layer_norm_eps: 1e-6,
                select_layer: -1,
            },
            llm: DecoderConfig {
                hidden_size: 64,
                intermediate_size: 128,
                num_hidden_layers: 2,
                num_attention_heads: 4,
                num_key_value_heads: 2,
                vocab_size,
                rms_norm_eps: 1e-6,
                rope_theta: 10_000.0,
                max_position_embeddings: 2048,
                tie_word_embeddings: true,
                qkv_bias: true,
            },
            progress_head: false,
            merge: 2,
        },
        // Our trainable default, sized from the measured 2-core training throughput
        // (d=128/4 layers: ~3,000 tokens/s forward+backward): 64x64 frames, 16 tokens a frame,
        // ~200-token samples. `small128`: the same model on 128x128 frames with 16-pixel
        // patches, the same 8x8 patch grid and 16 tokens a frame, so only the patch embedding
        // grows (docs/METHOD.md, "Frame resolution"). `small128w`: `small128` with a tower
        // twice as wide (192, 6 heads of 32), for landmarks a few pixels wide. `small64t`:
        // `small` with each 8-pixel patch its own image token (no 2x2 merge): 64 tokens a
        // frame, each an 8 x 8-pixel region, for landmarks a fifth of a merged token's region.
        // `small128p8`: 128x128 frames with `small`'s 8-pixel patches (a 16 x 16 grid, four
        // times the tower's tokens) merged 4 x 4 into `small`'s 16 tokens a frame. `small256`:
        // `small` with a decoder twice as wide (256, 8 heads of 32), for the caption's binding
        // of landmarks to their order.
        small if SMALL_PRESETS.contains(&small) => VlmConfig {
            vision: VitConfig {
                hidden_size: 96,
                intermediate_size: 384,
                num_hidden_layers: 4,
                num_attention_heads: 4,
                patch_size: 8,
                image_size: 64,
                layer_norm_eps: 1e-6,
                select_layer: -2,
            },
            llm: DecoderConfig {
                hidden_size: 128,
                intermediate_size: 384,
                num_hidden_layers: 4,
                num_attention_heads: 4,
                num_key_value_heads: 2,
                vocab_size,
                rms_norm_eps: 1e-6,
                rope_theta: 10_000.0,
                max_position_embeddings: 2048,
                tie_word_embeddings: true,
                qkv_bias: true,
            },
            progress_head: false,
            merge: 2,
        },
        // NVILA-2B: SigLIP-so400m at 448 px and Qwen2-1.5B.
        "nvila-2b" => VlmConfig {
            vision: VitConfig {
                hidden_size: 1152,
                intermediate_size: 4304,
                num_hidden_layers: 27,
                num_attention_heads: 16,
                patch_size: 14,
                image_size: 448,
                layer_norm_eps: 1e-6,
                select_layer: -2,
            },
            llm: DecoderConfig {
                hidden_size: 1536,
                intermediate_size: 8960,
                num_hidden_layers: 28,
                num_attention_heads: 12,
                num_key_value_heads: 2,
                vocab_size: vocab_size.max(151_936),
                rms_norm_eps: 1e-6,
                rope_theta: 1_000_000.0,
                max_position_embeddings: 32_768,
                tie_word_embeddings: true,
                qkv_bias: true,
            },
            progress_head: false,
            merge: 2,
        },
        other => return Err(RuntimeError::UnknownPreset(other.to_string())),
    };
    if name == "small128" || name == "small128w" {
        vlm.vision.patch_size = 16;
        vlm.vision.image_size = 128;
    }
    if name == "small64t" {
        vlm.merge = 1;
    }
    if name == "small128p8" {
        vlm.vision.image_size = 128;
        vlm.merge = 4;
    }
    if name == "small256" {
        vlm.llm.hidden_size = 256;
        vlm.llm.intermediate_size = 768;
        vlm.llm.num_attention_heads = 8;
        vlm.llm.num_key_value_heads = 4;
    }
    if name == "small128w" {
        vlm.vision.hidden_size = 192;
        vlm.vision.intermediate_size = 768;
        vlm.vision.num_attention_heads = 6;
    }
    Ok(ModelConfig {
        preset: name.to_string(),
        prm: vlm.clone(),
        pgvla: vlm,
        chunk: 3,
        window: DEFAULT_WINDOW,
        prm_window: None,
        history: HistoryMode::Streaming,
        max_progress_tokens: 96,
        max_instruction_tokens: 192,
        use_progress: true,
        progress: ProgressKind::Text,
        progress_decode: ProgressDecode::Greedy,
        progress_slot: false,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_module_has_its_window_and_longest_sequence() {
        let mut c = preset("tiny", 100).unwrap();
        assert_eq!(c.window_of(Module::Prm), 8);
        assert_eq!(c.max_sequence(Module::Prm), c.max_sequence(Module::PgVla));
        c.prm_window = Some(20);
        assert_eq!(c.window_of(Module::Prm), 20);
        assert_eq!(c.window_of(Module::PgVla), 8);
        let per = c.prm.tokens_per_frame() + 1;
        assert_eq!(
            c.max_sequence(Module::Prm) - c.max_sequence(Module::PgVla),
            12 * per
        );
        c.validate().unwrap();
        c.prm_window = Some(1);
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("prm_window"), "{e}");
        // Absent from a config.json written before it existed, and not written when unset.
        c.prm_window = None;
        let json = serde_json::to_string(&c).unwrap();
        assert!(!json.contains("prm_window"));
        let back: ModelConfig = serde_json::from_str(&json).unwrap();
        assert_eq!(back, c);
    }

    /// The 128-pixel presets keep small's 8 x 8 patch grid and 16 tokens a frame, so the
    /// decoder and every sequence cost what they cost; `small128w` widens only the tower.
    #[test]
    fn the_128_pixel_presets_change_only_the_tower() {
        let small = preset("small", 100).unwrap();
        for name in ["small128", "small128w"] {
            let c = preset(name, 100).unwrap();
            c.validate().unwrap();
            let v = &c.pgvla.vision;
            assert_eq!((v.image_size, v.patch_size), (128, 16), "{name}");
            assert_eq!(c.pgvla.tokens_per_frame(), small.pgvla.tokens_per_frame());
            assert_eq!(c.pgvla.llm, small.pgvla.llm, "{name}");
            assert_eq!(c.prm, c.pgvla, "{name}");
            assert_eq!(v.hidden_size % v.num_attention_heads, 0, "{name}");
        }
        let wide = preset("small128w", 100).unwrap().pgvla.vision;
        assert_eq!(small.pgvla.tokens_per_frame(), 16);
        assert_eq!((wide.hidden_size, wide.intermediate_size), (192, 768));
        assert_eq!(
            preset("small128", 100).unwrap().pgvla.vision.hidden_size,
            96
        );
    }

    /// `small64t` is `small` without the 2x2 merge: four times the tokens a frame, the same
    /// tower and decoder; `merge` is written only where it is not NVILA's 2, and runs from 1 to
    /// the patch grid's side.
    #[test]
    fn the_unmerged_preset_has_four_times_the_tokens() {
        let small = preset("small", 100).unwrap();
        let c = preset("small64t", 100).unwrap();
        c.validate().unwrap();
        assert_eq!(
            c.pgvla.tokens_per_frame(),
            4 * small.pgvla.tokens_per_frame()
        );
        assert_eq!(c.pgvla.vision, small.pgvla.vision);
        assert_eq!(c.pgvla.llm, small.pgvla.llm);
        assert!(!serde_json::to_string(&small).unwrap().contains("merge"));
        let json = serde_json::to_string(&c).unwrap();
        assert!(json.contains("\"merge\":1"), "{json}");
        assert_eq!(serde_json::from_str::<ModelConfig>(&json).unwrap(), c);
        for m in [0, 9] {
            let mut bad = c.clone();
            bad.prm.merge = m;
            let e = bad.validate().unwrap_err().to_string();
            assert!(e.contains("merge") && e.contains(&m.to_string()), "{e}");
        }
    }

    /// `small128p8`: 128-pixel frames at `small`'s 8-pixel patches (256 a frame, four times
    /// `small`'s), merged 4 x 4 into `small`'s 16 tokens; the projector reads 16 patches' channels.
    #[test]
    fn the_fine_patch_preset_merges_sixteen_patches_a_token() {
        let small = preset("small", 100).unwrap();
        let c = preset("small128p8", 100).unwrap();
        c.validate().unwrap();
        let v = &c.pgvla.vision;
        assert_eq!((v.image_size, v.patch_size), (128, 8));
        assert_eq!((v.image_size / v.patch_size).pow(2), 256);
        assert_eq!(c.pgvla.tokens_per_frame(), small.pgvla.tokens_per_frame());
        assert_eq!(c.pgvla.llm, small.pgvla.llm);
        let json = serde_json::to_string(&c).unwrap();
        assert!(json.contains("\"merge\":4"), "{json}");
        for name in SMALL_PRESETS {
            preset(name, 100).unwrap().validate().unwrap();
        }
    }

    /// `small256`: `small`'s tower and frames, a decoder twice as wide with `small`'s head size.
    #[test]
    fn the_wide_decoder_preset_keeps_the_tower_and_the_head_size() {
        let small = preset("small", 100).unwrap();
        let c = preset("small256", 100).unwrap();
        c.validate().unwrap();
        assert_eq!(c.pgvla.vision, small.pgvla.vision);
        assert_eq!(c.pgvla.tokens_per_frame(), small.pgvla.tokens_per_frame());
        let (l, s) = (&c.pgvla.llm, &small.pgvla.llm);
        assert_eq!(l.hidden_size, 2 * s.hidden_size);
        assert_eq!(
            l.hidden_size / l.num_attention_heads,
            s.hidden_size / s.num_attention_heads
        );
        assert_eq!(l.num_hidden_layers, s.num_hidden_layers);
    }
}
