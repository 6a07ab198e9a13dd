//! Constrained decoding: the canonical CoT format (`COT_FORMAT.md`) as a regular expression enforced on
//! the token stream with outlines-core's token-level index.
//!
//! Why outlines-core: it compiles a regex against the vocabulary once into a state × token transition
//! table, so each decoding step is a table lookup; built without default features it depends only on
//! regex-automata, serde and bincode (llguidance's tokenizers glue would pull a second `tokenizers`
//! version, SPEC §14). Our grammar is regular, which is exactly what it serves.

use std::collections::HashMap;

use outlines_core::prelude::{Index, Vocabulary};

use super::TokenConstraint;
use crate::prompt::byte_level::token_bytes;
use crate::prompt::tokenizer::Tokenizer;

/// The canonical plan: one field per line, six waypoints with two decimals and explicit signs, after
/// an optional `Scene:` line (what the camera shows; EchoVLA-mini writes one, the parser keeps it as
/// reasoning). Free-text fields are bounded so that a constrained generation always finishes.
pub fn canonical_cot_regex(waypoints: usize) -> String {
    let number = r"[+-](0|[1-9][0-9]?)\.[0-9]{2}";
    let point = format!(r"\({number}, {number}\)");
    let more = waypoints.saturating_sub(1);
    format!(
        "(Scene: [A-Za-z0-9 ,.;()/-]{{1,100}}\n)?\
         Audio analysis: [A-Za-z0-9 ,.'\"!?-]{{1,120}}\n\
         Emotion: (normal|urgent|hesitant)\n\
         Arousal: (0\\.[0-9]{{2}}|1\\.00)\n\
         Meta action: [a-z ,]{{1,40}}\n\
         Trajectory: \\[{point}(, {point}){{{more}}}\\]"
    )
}

#[derive(Debug, thiserror::Error)]
pub enum ConstraintError {
    #[error("cannot compile the output grammar: {0}")]
    Compile(String),
}

/// A compiled grammar for one tokenizer (shared by all requests).
pub struct CompiledGrammar {
    index: Index,
    eos_token_id: u32,
}

impl CompiledGrammar {
    /// Compiles `regex` over the tokenizer's byte-level vocabulary; `eos_token_id` ends the output.
    pub fn new(
        regex: &str,
        tokenizer: &Tokenizer,
        eos_token_id: u32,
    ) -> Result<Self, ConstraintError> {
        let mut vocab = Vocabulary::new(eos_token_id);
        let mut by_bytes: HashMap<Vec<u8>, Vec<u32>> = HashMap::new();
        for (token, id) in tokenizer.inner().get_vocab(false) {
            if let Some(bytes) = token_bytes(&token) {
                by_bytes.entry(bytes).or_default().push(id);
            }
        }
        for (bytes, ids) in by_bytes {
            for id in ids {
                if id != eos_token_id {
                    vocab
                        .try_insert(bytes.clone(), id)
                        .map_err(|e| ConstraintError::Compile(e.to_string()))?;
                }
            }
        }
        let index =
            Index::new(regex, &vocab).map_err(|e| ConstraintError::Compile(e.to_string()))?;
        Ok(Self {
            index,
            eos_token_id,
        })
    }

    /// A fresh walk through the grammar for one generation.
    pub fn start(&self) -> GrammarState<'_> {
        GrammarState {
            grammar: self,
            state: Some(self.index.initial_state()),
        }
    }

    /// A walk resumed where [`GrammarState::position`] left it (a generation stepped by the engine
    /// keeps only its position between steps).
    pub fn resume(&self, position: GrammarPosition) -> GrammarState<'_> {
        GrammarState {
            grammar: self,
            state: position.0,
        }
    }
}

/// Where a walk through a grammar stands, without the grammar.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GrammarPosition(Option<u32>);

/// Where one generation stands in the grammar.
pub struct GrammarState<'a> {
    grammar: &'a CompiledGrammar,
    /// `None` once a token left the grammar (cannot happen through `allowed`).
    state: Option<u32>,
}

impl GrammarState<'_> {
    pub fn position(&self) -> GrammarPosition {
        GrammarPosition(self.state)
    }
}

impl TokenConstraint for GrammarState<'_> {
    fn allowed(&mut self, vocab_size: usize) -> Option<Vec<bool>> {
        let mut mask = vec![false; vocab_size];
        let eos = self.grammar.eos_token_id as usize;
        match self.state {
            Some(state) => {
                if let Some(tokens) = self.grammar.index.allowed_tokens_iter(&state) {
                    for &t in tokens {
                        if (t as usize) < vocab_size {
                            mask[t as usize] = true;
                        }
                    }
                }
                // A final state with nothing more to add: only the end remains.
                if self.grammar.index.is_final_state(&state) && eos < vocab_size {
                    mask[eos] = true;
                }
            }
            None => {
                if eos < vocab_size {
                    mask[eos] = true;
                }
            }
        }
        Some(mask)
    }

    fn advance(&mut self, token: u32) {
        self.state = self
            .state
            .and_then(|s| self.grammar.index.next_state(&s, &token));
    }

    fn is_complete(&self) -> bool {
        self.state
            .map(|s| self.grammar.index.is_final_state(&s))
            .unwrap_or(false)
    }
}
