//! Tokens: a Hugging Face tokenizer.json (the `tokenizers` crate) and the InternVL chat template
//! (`internvl2_5`: `<|im_start|>role\n ... <|im_end|>\n`), with each camera image expanded to
//! `<img>` + (256 x tiles) `<IMG_CONTEXT>` + `</img>` (256 for InternVL3's 448 / 14 tiles; the model's
//! config sets the count, [`ChatTokenizer::with_tokens_per_tile`]).

use std::path::Path;

use crate::{DataError, Result};

/// InternVL's own default system message (template internvl2_5).
pub const INTERNVL_SYSTEM: &str = "你是书生·万象，英文名是InternVL，是由上海人工智能实验室、清华大学及多家合作单位联合开发的多模态大语言模型。";
/// Image embeddings per 448 tile after pixel shuffle in InternVL3: (448/14)^2 x 0.5^2.
pub const TOKENS_PER_TILE: usize = 256;

/// A tokenizer with the ids of the special tokens the template uses.
pub struct ChatTokenizer {
    tok: tokenizers::Tokenizer,
    pub im_start: u32,
    pub im_end: u32,
    pub img_start: u32,
    pub img_end: u32,
    pub img_context: u32,
    /// `<IMG_CONTEXT>` tokens per image tile: the model's patch grid after pixel shuffle.
    pub tokens_per_tile: usize,
}

impl ChatTokenizer {
    pub fn from_file(path: &Path) -> Result<ChatTokenizer> {
        let tok = tokenizers::Tokenizer::from_file(path)
            .map_err(|e| DataError::BadInput { what: format!("tokenizer {}", path.display()), message: e.to_string() })?;
        let id = |t: &str| {
            tok.token_to_id(t).ok_or_else(|| DataError::BadInput {
                what: format!("tokenizer {}", path.display()),
                message: format!("has no special token {t} (an InternVL tokenizer has <|im_start|>, <|im_end|>, <img>, </img>, <IMG_CONTEXT>)"),
            })
        };
        Ok(ChatTokenizer { im_start: id("<|im_start|>")?, im_end: id("<|im_end|>")?, img_start: id("<img>")?, img_end: id("</img>")?, img_context: id("<IMG_CONTEXT>")?, tokens_per_tile: TOKENS_PER_TILE, tok })
    }

    /// The tokenizer for a model whose tiles give `n` image embeddings each (its config's
    /// `(image_size / patch_size)^2 x downsample_ratio^2`).
    pub fn with_tokens_per_tile(mut self, n: usize) -> ChatTokenizer {
        self.tokens_per_tile = n;
        self
    }

    /// Token ids of `text`, special tokens recognised, nothing added.
    pub fn encode(&self, text: &str) -> Result<Vec<u32>> {
        let enc = self.tok.encode(text, false).map_err(|e| DataError::BadInput { what: "tokenizing".into(), message: e.to_string() })?;
        Ok(enc.get_ids().to_vec())
    }

    pub fn decode(&self, ids: &[u32], skip_special: bool) -> Result<String> {
        self.tok.decode(ids, skip_special).map_err(|e| DataError::BadInput { what: "detokenizing".into(), message: e.to_string() })
    }

    /// The most UTF-8 bytes any token of the vocabulary (special tokens included) is spelt with: a
    /// text of n bytes is at least n / this many tokens (byte-level BPE spells each byte with one or
    /// two bytes, so this bounds the decoded bytes from above).
    pub fn max_token_bytes(&self) -> usize {
        self.tok.get_vocab(true).keys().map(|k| k.len()).max().unwrap_or(1).max(1)
    }

    pub fn vocab_size(&self) -> usize {
        self.tok.get_vocab_size(true)
    }

    /// The prompt's ids, checking that the image tokens are exactly `tokens_per_tile` per tile.
    pub fn encode_prompt(&self, prompt: &ChatPrompt) -> Result<Vec<u32>> {
        let ids = self.encode(&prompt.text(self.tokens_per_tile))?;
        let n = ids.iter().filter(|&&i| i == self.img_context).count();
        let want = self.tokens_per_tile * prompt.images.iter().map(|i| i.tiles).sum::<usize>();
        if n != want {
            return Err(DataError::BadInput { what: "prompt".into(), message: format!("{n} <IMG_CONTEXT> tokens for {want} image embeddings") });
        }
        Ok(ids)
    }
}

/// One image of a prompt: its label ("FRONT") and its tile count.
#[derive(Debug, Clone, PartialEq)]
pub struct PromptImage {
    pub label: String,
    pub tiles: usize,
}

/// A user turn with images, in the internvl2_5 template.
#[derive(Debug, Clone, PartialEq)]
pub struct ChatPrompt {
    pub system: Option<String>,
    pub images: Vec<PromptImage>,
    pub question: String,
}

impl ChatPrompt {
    /// `<|im_start|>system\n{system}<|im_end|>\n<|im_start|>user\n{label}: <img>...</img>\n...{question}<|im_end|>\n<|im_start|>assistant\n`
    pub fn text(&self, tokens_per_tile: usize) -> String {
        let mut turns = Vec::with_capacity(2);
        if let Some(sys) = &self.system {
            turns.push(ChatTurn { role: "system".into(), pieces: vec![Piece::Text(sys.clone())] });
        }
        let mut user = Vec::with_capacity(3 * self.images.len() + 1);
        for img in &self.images {
            user.extend([Piece::Text(format!("{}: ", img.label)), Piece::Image { tiles: img.tiles }, Piece::Text("\n".into())]);
        }
        user.push(Piece::Text(self.question.clone()));
        turns.push(ChatTurn { role: "user".into(), pieces: user });
        chat_text(&turns, tokens_per_tile)
    }
}

/// One turn of a conversation: its role and its text and images in order.
#[derive(Debug, Clone, PartialEq)]
pub struct ChatTurn {
    pub role: String,
    pub pieces: Vec<Piece>,
}

#[derive(Debug, Clone, PartialEq)]
pub enum Piece {
    Text(String),
    /// An image of `tiles` tiles: `<img>` + (tokens per tile x tiles) `<IMG_CONTEXT>` + `</img>`.
    Image { tiles: usize },
}

/// The internvl2_5 template of a conversation, ending where the assistant's answer starts:
/// `<|im_start|>{role}\n{pieces}<|im_end|>\n` per turn, then `<|im_start|>assistant\n`; each image
/// tile is `tokens_per_tile` `<IMG_CONTEXT>`.
pub fn chat_text(turns: &[ChatTurn], tokens_per_tile: usize) -> String {
    let mut s = String::new();
    for t in turns {
        s.push_str("<|im_start|>");
        s.push_str(&t.role);
        s.push('\n');
        for p in &t.pieces {
            match p {
                Piece::Text(text) => s.push_str(text),
                Piece::Image { tiles } => {
                    s.push_str("<img>");
                    s.push_str(&"<IMG_CONTEXT>".repeat(tokens_per_tile * tiles));
                    s.push_str("</img>");
                }
            }
        }
        s.push_str("<|im_end|>\n");
    }
    s.push_str("<|im_start|>assistant\n");
    s
}

/// The assistant's answer as it follows the prompt in training: `{answer}<|im_end|>\n`.
pub fn answer_text(answer: &str) -> String {
    format!("{answer}<|im_end|>\n")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fixture(name: &str) -> std::path::PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/tokenizer").join(name)
    }

    /// Against Hugging Face `tokenizers` (scripts/reference/tokenizer_fixture.py).
    #[test]
    fn prompt_ids_equal_hugging_face() {
        let tok = ChatTokenizer::from_file(&fixture("tokenizer.json")).unwrap();
        let want: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(fixture("expected.json")).unwrap()).unwrap();
        let ids = |k: &str| -> Vec<u32> { want[k].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as u32).collect() };
        assert_eq!(tok.img_context as u64, want["special"]["<IMG_CONTEXT>"].as_u64().unwrap());
        let prompt = ChatPrompt {
            system: Some("You are a driving assistant.".into()),
            images: vec![PromptImage { label: "FRONT".into(), tiles: 1 }, PromptImage { label: "SIDE_LEFT".into(), tiles: 2 }],
            question: "Intent: GO_LEFT. Describe the scene and plan the next 5 seconds.".into(),
        };
        let got = tok.encode_prompt(&prompt).unwrap();
        assert_eq!(got, ids("two_images"));
        assert_eq!(got.iter().filter(|&&i| i == tok.img_context).count(), 3 * 256);
        let answer = "Observation: I am driving at 8.5 m/s; stop within 30 m.";
        assert_eq!(tok.encode(&answer_text(answer)).unwrap(), ids("answer"));
        assert_eq!(tok.decode(&ids("answer"), true).unwrap(), answer.to_string() + "\n");
    }

    /// A model with another patch grid gets its own count per tile, and the check follows it.
    #[test]
    fn tokens_per_tile_follow_the_model() {
        let tok = ChatTokenizer::from_file(&fixture("tokenizer.json")).unwrap().with_tokens_per_tile(64);
        let prompt = ChatPrompt { system: None, images: vec![PromptImage { label: "FRONT".into(), tiles: 2 }], question: "Go.".into() };
        let got = tok.encode_prompt(&prompt).unwrap();
        assert_eq!(got.iter().filter(|&&i| i == tok.img_context).count(), 2 * 64);
        let e = tok.encode(&prompt.text(256)).unwrap();
        assert_eq!(e.iter().filter(|&&i| i == tok.img_context).count(), 2 * 256);
    }

    #[test]
    fn missing_special_token_is_named() {
        let dir = std::env::temp_dir().join(format!("ogd-tok-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let text = std::fs::read_to_string(fixture("tokenizer.json")).unwrap().replace("<IMG_CONTEXT>", "<IMG_CTX>");
        let p = dir.join("tokenizer.json");
        std::fs::write(&p, text).unwrap();
        let e = ChatTokenizer::from_file(&p).err().unwrap().to_string();
        assert!(e.contains("tokenizer.json") && e.contains("<IMG_CONTEXT>"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
