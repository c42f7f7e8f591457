//! `pthink init`, `quantize`, `import-nvila`, `info`: model directories.

use super::{bytes_h, human, spinner};
use anyhow::{bail, Context, Result};
use pthink_runtime::cache::KvCache;
use pthink_runtime::weights::{self as weights, io as wio, nvila};
use pthink_runtime::{ModelConfig, ModelDir, Module, Precision, Tokenizer, Vlm};
use std::path::Path;

pub(crate) fn write_model_dir(out: &Path, cfg: &ModelConfig, tok: &Tokenizer) -> Result<ModelDir> {
    let d = ModelDir::create(out)?;
    d.write_config(cfg)?;
    d.write_tokenizer(tok)?;
    Ok(d)
}

pub(crate) fn init(preset: &str, precision: Precision, out: &Path, seed: u64) -> Result<()> {
    let bar = spinner("building the tokenizer from the simulator's instructions");
    let texts = pthink_trainer::data::sim_instruction_texts()?;
    let tok = Tokenizer::word_level(texts.iter().map(|s| s.as_str()))?;
    let cfg = pthink_runtime::preset(preset, tok.vocab_size())?;
    let d = write_model_dir(out, &cfg, &tok)?;
    for (k, (module, vcfg)) in [(Module::Prm, &cfg.prm), (Module::PgVla, &cfg.pgvla)]
        .into_iter()
        .enumerate()
    {
        bar.set_message(format!("{module}: random {precision} weights"));
        let bytes = weights::random_module_bytes(vcfg, seed.wrapping_add(k as u64), precision)?;
        d.write_weights(module, precision, &bytes)?;
    }
    bar.finish_and_clear();
    eprintln!(
        "wrote {} ({preset}, {precision}, seed {seed})",
        out.display()
    );
    Ok(())
}

pub(crate) fn quantize(model: &Path, precision: Precision, out: &Path) -> Result<()> {
    let src = ModelDir::open(model)?;
    let cfg = src.config()?;
    let dst = ModelDir::create(out)?;
    for (module, vcfg) in [(Module::Prm, &cfg.prm), (Module::PgVla, &cfg.pgvla)] {
        let from = src.most_precise(module)?;
        let path = src.weights_path(module, from);
        let bytes = src.read_weights(module, from)?;
        let store = wio::deserialize(&path.display().to_string(), &bytes, false)?;
        let encoded = weights::module_bytes(vcfg, &store, precision)?;
        dst.write_weights(module, precision, &encoded)?;
        eprintln!(
            "{module}: {} ({from}) -> {} ({precision})",
            path.display(),
            dst.weights_path(module, precision).display()
        );
    }
    if dst != src {
        for name in [ModelDir::CONFIG, ModelDir::TOKENIZER] {
            dst.write_raw(name, &src.read(name)?)?;
        }
    }
    Ok(())
}

pub(crate) fn import_nvila(from: &Path, out: &Path, precision: Precision) -> Result<()> {
    let bar = spinner("importing");
    let imported = nvila::import(from).with_context(|| format!("importing {}", from.display()))?;
    let mut cfg = pthink_runtime::preset("tiny", imported.config.llm.vocab_size)?;
    cfg.preset = "nvila-import".into();
    cfg.prm = imported.config.clone();
    cfg.pgvla = imported.config.clone();
    cfg.validate()?;
    let d = write_model_dir(out, &cfg, &imported.tokenizer)?;
    // Both modules start from the same NVILA checkpoint, as in the paper.
    let bytes = weights::module_bytes(&imported.config, &imported.store, precision)?;
    for module in Module::ALL {
        d.write_weights(module, precision, &bytes)?;
    }
    bar.finish_and_clear();
    eprintln!(
        "imported {} -> {} ({precision})",
        from.display(),
        out.display()
    );
    Ok(())
}

pub(crate) fn info(model: Option<&Path>, preset: Option<&str>) -> Result<()> {
    let cfg = match (model, preset) {
        (Some(m), _) => {
            let cfg = ModelDir::open(m)?.config()?;
            println!("model: {}  (preset {})", m.display(), cfg.preset);
            cfg
        }
        (None, Some(p)) => {
            let vocab = pthink_trainer::run::sim_tokenizer()?.vocab_size();
            let cfg = pthink_runtime::preset(p, vocab)?;
            println!("preset: {p} (vocabulary of the sim's tokenizer where the preset allows)");
            cfg
        }
        (None, None) => bail!("pass --model DIR or --preset NAME"),
    };
    println!(
        "chunk K = {}, history {:?}, window W = {} frames (PRM {}), progress <= {} tokens, progress in PG-VLA prompt: {}",
        cfg.chunk,
        cfg.history,
        cfg.window,
        cfg.window_of(Module::Prm),
        cfg.max_progress_tokens,
        cfg.use_progress
    );
    // Both modules' int8 files, their tensors once loaded, and their KV caches.
    let (mut file, mut resident, mut kv) = (0, 0, 0);
    let mut bad = Vec::new();
    for (module, v) in [(Module::Prm, &cfg.prm), (Module::PgVla, &cfg.pgvla)] {
        let n = weights::ParamCounts::of(v);
        let (vis, proj, llm, total) = (n.vision, n.projector, n.llm, n.total());
        println!("\n{module}:");
        println!(
            "  vision   {} wide, {} layers ({} run, select_layer {}), {} heads, MLP {}, patch {}, {} px -> {} tokens/frame",
            v.vision.hidden_size,
            v.vision.num_hidden_layers,
            v.vision_layers_used(),
            v.vision.select_layer,
            v.vision.num_attention_heads,
            v.vision.intermediate_size,
            v.vision.patch_size,
            v.vision.image_size,
            v.tokens_per_frame()
        );
        println!(
            "  decoder  hidden {}, {} layers, {} heads, {} KV heads, FFN {}, vocab {}, rope_theta {}",
            v.llm.hidden_size,
            v.llm.num_hidden_layers,
            v.llm.num_attention_heads,
            v.llm.num_key_value_heads,
            v.llm.intermediate_size,
            v.llm.vocab_size,
            v.llm.rope_theta
        );
        println!(
            "  parameters: {} total = vision {} + projector {} + decoder {}",
            human(total),
            human(vis),
            human(proj),
            human(llm)
        );
        let sizes: Vec<String> = Precision::ALL
            .iter()
            .map(|&p| format!("{} {}", p, bytes_h(weights::module_size(v, p))))
            .collect();
        println!("  bytes: {}", sizes.join(", "));
        let module_kv = KvCache::bytes_for(&v.llm, cfg.max_sequence(module));
        println!(
            "  KV cache of one episode (f32, {} positions): {}",
            cfg.max_sequence(module),
            bytes_h(module_kv)
        );
        file += weights::module_size(v, Precision::Int8);
        resident += int8_resident_bytes(v);
        kv += module_kv;
        if let Some(model) = model {
            let d = ModelDir::at(model);
            for p in d.precisions(module) {
                let f = d.weights_path(module, p);
                let len = std::fs::metadata(&f).map(|m| m.len() as usize).unwrap_or(0);
                // The header and every tensor, checked by loading the module as the runtime
                // does: a truncated or mismatched file is reported here, not at serve time.
                let checked = d.read_weights(module, p).and_then(|bytes| {
                    let store =
                        wio::deserialize(&f.display().to_string(), &bytes, p == Precision::Int8)?;
                    Vlm::load(v, &weights::Loader::new(&store), cfg.max_sequence(module))?;
                    Ok(weights::specs(v).len())
                });
                match checked {
                    Ok(n) => println!(
                        "  file: {} ({}): {n} tensors, loads",
                        f.display(),
                        bytes_h(len)
                    ),
                    Err(e) => {
                        println!(
                            "  file: {} ({}): DOES NOT LOAD: {e}",
                            f.display(),
                            bytes_h(len)
                        );
                        bad.push(e.to_string());
                    }
                }
            }
        }
    }
    if !bad.is_empty() {
        bail!(
            "{} weights file(s) do not load:\n  {}",
            bad.len(),
            bad.join("\n  ")
        );
    }
    // The browser: int8 weights with f32 activations in one 4 GiB wasm32 address space.
    let (load, run) = (file + resident, resident + kv);
    let limit = 4usize << 30;
    println!(
        "\nwasm32 at int8 (estimate from the shapes): loading needs {} (the fetched files copied into \
         wasm memory + the tensors), an episode {} (tensors {} + KV caches {}); {} the 4 GiB limit",
        bytes_h(load),
        bytes_h(run),
        bytes_h(resident),
        bytes_h(kv),
        if load.max(run) < limit {
            "fits in"
        } else {
            "does NOT fit in"
        }
    );
    Ok(())
}

/// Bytes a module's tensors take once loaded at int8: Q8_0 blocks for the matrices, f32 for
/// the rest (norms, biases, patch embedding are upcast on load).
pub(crate) fn int8_resident_bytes(v: &pthink_runtime::VlmConfig) -> usize {
    weights::specs(v)
        .iter()
        .map(|s| {
            if s.quantizable() {
                s.numel() / 32 * 34
            } else {
                4 * s.numel()
            }
        })
        .sum()
}
