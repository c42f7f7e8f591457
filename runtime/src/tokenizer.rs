//! Tokenizers through the `tokenizers` crate (any `tokenizer.json`: our word-level ones, or
//! Qwen2's BPE for NVILA checkpoints), with the special tokens pthink needs: images, the 10
//! actions, the progress and actions markers, and eos.

use crate::error::{Result, RuntimeError};
use serde_json::json;

/// One of the 10 actions and its geometry (METHOD.md, "The task").
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ActionSpec {
    /// The name in files and over HTTP; the action token is `<name>`.
    pub name: &'static str,
    /// Metres moved along the heading (0 for turns and stop).
    pub forward_m: f32,
    /// Degrees turned, counter-clockwise positive (left_30 is 30, right_30 is -30).
    pub turn_deg: f32,
}

const fn act(name: &'static str, forward_m: f32, turn_deg: f32) -> ActionSpec {
    ActionSpec {
        name,
        forward_m,
        turn_deg,
    }
}

/// The 10 actions, in the order of the simulator's action indices.
pub const ACTIONS: [ActionSpec; 10] = [
    act("forward_25", 0.25, 0.0),
    act("forward_50", 0.50, 0.0),
    act("forward_75", 0.75, 0.0),
    act("left_15", 0.0, 15.0),
    act("left_30", 0.0, 30.0),
    act("left_45", 0.0, 45.0),
    act("right_15", 0.0, -15.0),
    act("right_30", 0.0, -30.0),
    act("right_45", 0.0, -45.0),
    act("stop", 0.0, 0.0),
];

/// The names of [`ACTIONS`], in order.
pub const ACTION_NAMES: [&str; 10] = {
    let mut names = [""; 10];
    let mut i = 0;
    while i < 10 {
        names[i] = ACTIONS[i].name;
        i += 1;
    }
    names
};

/// Special tokens, in id order for the tokenizers pthink builds.
pub const SPECIAL: [&str; 7] = [
    "<pad>",
    "<unk>",
    "<bos>",
    "<eos>",
    "<image>",
    "<progress>",
    "<actions>",
];

fn action_token(name: &str) -> String {
    format!("<{name}>")
}

/// Ids of the special tokens.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Special {
    pub bos: u32,
    pub eos: u32,
    pub image: u32,
    pub progress: u32,
    pub actions: u32,
    /// Action tokens, indexed like [`ACTION_NAMES`].
    pub action: [u32; 10],
}

#[derive(Clone)]
pub struct Tokenizer {
    inner: tokenizers::Tokenizer,
    pub special: Special,
    json: String,
}

impl std::fmt::Debug for Tokenizer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Tokenizer")
            .field("vocab_size", &self.vocab_size())
            .field("special", &self.special)
            .finish()
    }
}

/// Splits text the way our word-level tokenizers pre-tokenize it: lower case, whitespace,
/// each punctuation character on its own.
pub fn pre_tokenize(text: &str) -> Vec<String> {
    pre_tokenize_spans(text)
        .into_iter()
        .map(|(t, _)| t)
        .collect()
}

/// [`pre_tokenize`] with the byte range of each token in `text` (for highlighting a progress
/// prefix in the original instruction).
pub fn pre_tokenize_spans(text: &str) -> Vec<(String, std::ops::Range<usize>)> {
    let mut out = Vec::new();
    let mut word: Option<usize> = None;
    let push_word = |out: &mut Vec<(String, std::ops::Range<usize>)>, from: usize, to: usize| {
        out.push((text[from..to].to_lowercase(), from..to));
    };
    for (i, c) in text.char_indices() {
        let end = i + c.len_utf8();
        if c.is_whitespace() {
            if let Some(w) = word.take() {
                push_word(&mut out, w, i);
            }
        } else if c.is_ascii_punctuation() || !c.is_alphanumeric() {
            if let Some(w) = word.take() {
                push_word(&mut out, w, i);
            }
            push_word(&mut out, i, end);
        } else if word.is_none() {
            word = Some(i);
        }
    }
    if let Some(w) = word {
        push_word(&mut out, w, text.len());
    }
    out
}

impl Tokenizer {
    /// Parses a `tokenizer.json`; `name` identifies it in errors. The special tokens must be
    /// present (use [`Tokenizer::with_special_tokens`] to add them to a foreign tokenizer).
    pub fn from_bytes(name: &str, bytes: &[u8]) -> Result<Tokenizer> {
        let inner = tokenizers::Tokenizer::from_bytes(bytes)
            .map_err(|e| RuntimeError::Tokenizer(format!("{name}: {e}")))?;
        let json = String::from_utf8_lossy(bytes).into_owned();
        let special = find_special(&inner).map_err(|t| {
            RuntimeError::Tokenizer(format!("{name}: special token `{t}` is missing"))
        })?;
        Ok(Tokenizer {
            inner,
            special,
            json,
        })
    }

    /// A foreign tokenizer (e.g. Qwen2's) with pthink's special tokens added where missing.
    pub fn with_special_tokens(name: &str, bytes: &[u8]) -> Result<Tokenizer> {
        let mut inner = tokenizers::Tokenizer::from_bytes(bytes)
            .map_err(|e| RuntimeError::Tokenizer(format!("{name}: {e}")))?;
        let all: Vec<String> = SPECIAL
            .iter()
            .map(|s| s.to_string())
            .chain(ACTION_NAMES.iter().map(|a| action_token(a)))
            .collect();
        let missing: Vec<tokenizers::AddedToken> = all
            .iter()
            .filter(|t| inner.token_to_id(t).is_none())
            .map(|t| tokenizers::AddedToken::from(t.clone(), true))
            .collect();
        inner.add_special_tokens(&missing);
        let json = inner
            .to_string(false)
            .map_err(|e| RuntimeError::Tokenizer(format!("{name}: {e}")))?;
        Tokenizer::from_bytes(name, json.as_bytes())
    }

    /// A word-level tokenizer whose vocabulary is the special tokens followed by every word of
    /// `texts` (in first-seen order).
    pub fn word_level<'a>(texts: impl IntoIterator<Item = &'a str>) -> Result<Tokenizer> {
        let mut vocab: Vec<String> = SPECIAL.iter().map(|s| s.to_string()).collect();
        vocab.extend(ACTION_NAMES.iter().map(|a| action_token(a)));
        let n_special = vocab.len();
        let mut seen: std::collections::BTreeSet<String> = vocab.iter().cloned().collect();
        for t in texts {
            for w in pre_tokenize(t) {
                if seen.insert(w.clone()) {
                    vocab.push(w);
                }
            }
        }
        let map: serde_json::Map<String, serde_json::Value> = vocab
            .iter()
            .enumerate()
            .map(|(i, w)| (w.clone(), json!(i)))
            .collect();
        let added: Vec<serde_json::Value> = vocab[..n_special]
            .iter()
            .enumerate()
            .map(|(i, t)| {
                json!({"id": i, "content": t, "single_word": false, "lstrip": false,
                       "rstrip": false, "normalized": false, "special": true})
            })
            .collect();
        let doc = json!({
            "version": "1.0",
            "truncation": null,
            "padding": null,
            "added_tokens": added,
            "normalizer": {"type": "Lowercase"},
            "pre_tokenizer": {"type": "Sequence", "pretokenizers": [
                {"type": "WhitespaceSplit"},
                {"type": "Punctuation", "behavior": "Isolated"}
            ]},
            "post_processor": null,
            "decoder": null,
            "model": {"type": "WordLevel", "vocab": map, "unk_token": "<unk>"}
        });
        Tokenizer::from_bytes("(word-level)", doc.to_string().as_bytes())
    }

    pub fn encode(&self, text: &str) -> Result<Vec<u32>> {
        Ok(self
            .inner
            .encode(text, false)
            .map_err(|e| RuntimeError::Tokenizer(e.to_string()))?
            .get_ids()
            .to_vec())
    }

    pub fn decode(&self, ids: &[u32]) -> Result<String> {
        self.inner
            .decode(ids, true)
            .map_err(|e| RuntimeError::Tokenizer(e.to_string()))
    }

    /// Vocabulary size including added tokens.
    pub fn vocab_size(&self) -> usize {
        self.inner.get_vocab_size(true)
    }

    pub fn token_to_id(&self, t: &str) -> Option<u32> {
        self.inner.token_to_id(t)
    }

    /// The `tokenizer.json` text.
    pub fn to_json(&self) -> &str {
        &self.json
    }
}

fn find_special(t: &tokenizers::Tokenizer) -> std::result::Result<Special, String> {
    let id = |s: &str| t.token_to_id(s).ok_or_else(|| s.to_string());
    let mut action = [0u32; 10];
    for (i, a) in ACTION_NAMES.iter().enumerate() {
        action[i] = id(&action_token(a))?;
    }
    Ok(Special {
        bos: id("<bos>")?,
        eos: id("<eos>")?,
        image: id("<image>")?,
        progress: id("<progress>")?,
        actions: id("<actions>")?,
        action,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pre_tokenize_splits_words_and_punctuation_with_their_spans() {
        let text = "Walk out,  turn LEFT.Stop by the café's door";
        let spans = pre_tokenize_spans(text);
        let tokens: Vec<&str> = spans.iter().map(|(t, _)| t.as_str()).collect();
        assert_eq!(
            tokens,
            [
                "walk", "out", ",", "turn", "left", ".", "stop", "by", "the", "café", "'", "s",
                "door"
            ]
        );
        for (t, r) in &spans {
            assert_eq!(&text[r.clone()].to_lowercase(), t);
        }
        assert_eq!(pre_tokenize(text), tokens);
    }
}
