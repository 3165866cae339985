//! SentencePiece models read straight from their `.model` file (a serialised `ModelProto`), and
//! encoded exactly as the `sentencepiece` library encodes.
//!
//! Why: openpi ships PaliGemma's tokenizer as `paligemma_tokenizer.model`, not as the gated Hugging
//! Face `tokenizer.json`, so users of openpi checkpoints have only this file. The proto is parsed
//! with `prost` (message structs in [`proto`], field numbers from `sentencepiece_model.proto`).
//!
//! Why not a `tokenizers` model built from the proto (the `Unigram` and `BPE` models exist): the
//! ids must be the ones the policy was trained with, and `tokenizers` differs from
//! `sentencepiece` in ways that change ids:
//! - its BPE applies *merges* by rank, while SentencePiece's BPE repeatedly joins the adjacent
//!   pair whose joined piece has the best *score*, ties going to the leftmost pair. A piece that
//!   can be split several ways has one score but several merges of different ranks, so the two
//!   can choose different pairs; pieces marked UNUSED are merged through and then split back;
//! - its Unigram keeps path scores in f64, where SentencePiece stores each best path score as an
//!   f32 (candidates through a piece compared in f64, through an unknown character in f32), which
//!   decides near ties, and it scores user-defined pieces its own way;
//! - SentencePiece's normaliser (longest-match precompiled charsmap, whitespace collapsing,
//!   user-defined pieces exempt from normalisation) has no exact `tokenizers` equivalent.
//!
//! So this module follows the library's own algorithms: the normaliser, the BPE agenda and the
//! optimised Unigram Viterbi, then byte fallback (`<0xXX>` pieces for characters outside the
//! vocabulary) and the merging of consecutive unknowns when there is no byte fallback.
//! The reference is `sentencepiece` 0.2.0, the release openpi locks. Later releases changed how
//! Unigram scores user-defined pieces (0.2.3 gives other ids for some texts with them); their BPE
//! gives the same ids on every test string. `tests/sentencepiece.rs` checks the ids against
//! `sentencepiece` 0.2.0 itself for thousands of strings on five trained models (fixtures made by
//! `scripts/gen_sentencepiece_fixtures.py`).
//!
//! Supported: BPE and Unigram models (PaliGemma's is BPE with byte fallback, the `identity`
//! normaliser, no dummy prefix and whitespace kept as is), any precompiled charsmap, dummy prefix
//! or suffix, extra-whitespace removal, user-defined, control, unused and byte pieces. Not: WORD
//! and CHAR models (rejected at load), sampling and n-best, and the denormaliser on decoding
//! (decoding is for logs). The only I/O is reading the file given to [`SentencePiece::from_file`].

use std::collections::{HashMap, VecDeque};
use std::path::Path;

use super::error::PreprocessError;

/// The messages of `sentencepiece_model.proto` (proto2) that encoding needs. Unknown fields (the
/// rest of the trainer settings, self-test data) are skipped by the decoder.
pub mod proto {
    /// `ModelProto`: the whole `.model` file.
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct ModelProto {
        /// The vocabulary, in id order.
        #[prost(message, repeated, tag = "1")]
        pub pieces: Vec<SentencePiece>,
        /// Training settings; `None` reads as all defaults (a Unigram model).
        #[prost(message, optional, tag = "2")]
        pub trainer_spec: Option<TrainerSpec>,
        /// The normaliser applied before encoding; `None` reads as all defaults.
        #[prost(message, optional, tag = "3")]
        pub normalizer_spec: Option<NormalizerSpec>,
        /// The denormaliser for decoding; parsed but not applied (decoding is for logs).
        #[prost(message, optional, tag = "5")]
        pub denormalizer_spec: Option<NormalizerSpec>,
    }

    /// `ModelProto.SentencePiece`: one vocabulary entry; its index is its id.
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct SentencePiece {
        /// The piece's text, `▁` (U+2581) standing for a space; must be non-empty.
        #[prost(string, optional, tag = "1")]
        pub piece: Option<String>,
        /// BPE: merge priority (higher joins first); Unigram: log probability.
        #[prost(float, optional, tag = "2")]
        pub score: Option<f32>,
        #[prost(enumeration = "PieceType", optional, tag = "3", default = "Normal")]
        /// A [`PieceType`] as its proto number; `None` means [`PieceType::Normal`].
        pub r#type: Option<i32>,
    }

    /// `ModelProto.SentencePiece.Type`.
    #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, prost::Enumeration)]
    #[repr(i32)]
    pub enum PieceType {
        /// An ordinary vocabulary piece that segmentation can produce.
        Normal = 1,
        /// The one piece that stands for text outside the vocabulary (`<unk>`).
        Unknown = 2,
        /// A special such as BOS, EOS or padding: never produced from text.
        Control = 3,
        /// A piece kept whole wherever it occurs in the text, exempt from normalisation.
        UserDefined = 4,
        /// A piece never output: BPE joins through it and splits it back, Unigram skips it.
        Unused = 5,
        /// One of the 256 `<0xXX>` byte-fallback pieces.
        Byte = 6,
    }

    /// `TrainerSpec.ModelType`.
    #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, prost::Enumeration)]
    #[repr(i32)]
    pub enum ModelType {
        /// Unigram language model (Viterbi segmentation).
        Unigram = 1,
        /// Byte-pair encoding by piece score.
        Bpe = 2,
        /// Whitespace-separated words (rejected at load).
        Word = 3,
        /// One piece per character (rejected at load).
        Char = 4,
    }

    /// `TrainerSpec`: the training settings, of which encoding reads the model type, byte
    /// fallback, whitespace-as-suffix and the special pieces' names.
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct TrainerSpec {
        /// A [`ModelType`] as its proto number; `None` means Unigram.
        #[prost(enumeration = "ModelType", optional, tag = "3", default = "Unigram")]
        pub model_type: Option<i32>,
        #[prost(int32, optional, tag = "4", default = "8000")]
        /// The vocabulary size asked of the trainer (not read: the piece count is the size).
        pub vocab_size: Option<i32>,
        #[prost(bool, optional, tag = "24", default = "false")]
        /// Whether `▁` ends pieces instead of starting them (the dummy prefix becomes a suffix).
        pub treat_whitespace_as_suffix: Option<bool>,
        #[prost(bool, optional, tag = "26", default = "false")]
        /// Trainer setting allowing pieces made only of whitespace (not read when encoding).
        pub allow_whitespace_only_pieces: Option<bool>,
        #[prost(bool, optional, tag = "25", default = "false")]
        /// Trainer setting splitting numbers into single digits (not read when encoding).
        pub split_digits: Option<bool>,
        #[prost(bool, optional, tag = "35", default = "false")]
        /// Whether unknown characters are encoded as their UTF-8 bytes' `<0xXX>` pieces.
        pub byte_fallback: Option<bool>,
        #[prost(int32, optional, tag = "40", default = "0")]
        /// The trainer's id for `<unk>` (not read: the UNKNOWN piece is found by type).
        pub unk_id: Option<i32>,
        #[prost(int32, optional, tag = "41", default = "1")]
        /// The trainer's id for BOS (not read: BOS is found by [`Self::bos_piece`]).
        pub bos_id: Option<i32>,
        #[prost(int32, optional, tag = "42", default = "2")]
        /// The trainer's id for EOS (not read: EOS is found by [`Self::eos_piece`]).
        pub eos_id: Option<i32>,
        #[prost(int32, optional, tag = "43", default = "-1")]
        /// The trainer's id for padding, -1 for none (not read: found by [`Self::pad_piece`]).
        pub pad_id: Option<i32>,
        #[prost(string, optional, tag = "44")]
        /// What decoding writes for an unknown piece; `None` means ` ⁇ `.
        pub unk_surface: Option<String>,
        #[prost(string, optional, tag = "45")]
        /// The unknown piece's text (not read: the UNKNOWN piece is found by type).
        pub unk_piece: Option<String>,
        #[prost(string, optional, tag = "46")]
        /// The BOS piece's text; `None` or empty means `<s>`.
        pub bos_piece: Option<String>,
        #[prost(string, optional, tag = "47")]
        /// The EOS piece's text; `None` or empty means `</s>`.
        pub eos_piece: Option<String>,
        #[prost(string, optional, tag = "48")]
        /// The padding piece's text; `None` or empty means `<pad>`.
        pub pad_piece: Option<String>,
    }

    /// `NormalizerSpec`: how text is rewritten before segmentation.
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct NormalizerSpec {
        /// The normaliser's name (`identity`, `nmt_nfkc`, ...), for information only.
        #[prost(string, optional, tag = "1")]
        pub name: Option<String>,
        #[prost(bytes = "vec", optional, tag = "2")]
        /// The normalisation rules as a compiled double-array trie; empty or `None`: no rewriting.
        pub precompiled_charsmap: Option<Vec<u8>>,
        #[prost(bool, optional, tag = "3", default = "true")]
        /// Whether a space is put before the text (after it with whitespace as suffix).
        pub add_dummy_prefix: Option<bool>,
        #[prost(bool, optional, tag = "4", default = "true")]
        /// Whether leading, trailing and repeated spaces are removed.
        pub remove_extra_whitespaces: Option<bool>,
        #[prost(bool, optional, tag = "5", default = "true")]
        /// Whether spaces are written as `▁` (U+2581) before segmentation.
        pub escape_whitespaces: Option<bool>,
    }
}

use proto::{ModelType, PieceType};

/// U+2581 LOWER ONE EIGHTH BLOCK, SentencePiece's visible space.
const SPACE_SYMBOL: &[u8] = "\u{2581}".as_bytes();
/// What `decode` writes for an unknown piece when the model names no `unk_surface`.
const DEFAULT_UNK_SURFACE: &str = " \u{2047} ";
/// Unigram: an unknown character costs this much below the worst piece.
const UNK_PENALTY: f32 = 10.0;

/// Which segmentation algorithm the model uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Algorithm {
    /// Byte-pair encoding: repeatedly join the adjacent pair with the best-scoring piece.
    Bpe,
    /// Unigram: the segmentation with the highest total score (Viterbi).
    Unigram,
}

/// The segmentation algorithm with what it needs beyond the piece maps.
#[derive(Clone, Debug)]
enum Segmenter {
    Bpe,
    /// Every piece of `SentencePiece::normal`, for the lattice.
    Unigram(Trie),
}

#[derive(Clone, Debug)]
struct Piece {
    text: String,
    score: f32,
    kind: PieceType,
}

/// A loaded SentencePiece model that encodes as `SentencePieceProcessor.encode` does.
#[derive(Clone)]
pub struct SentencePiece {
    pieces: Vec<Piece>,
    segmenter: Segmenter,
    /// NORMAL, USER_DEFINED and UNUSED pieces: the ones segmentation can produce.
    normal: HashMap<Box<[u8]>, u32>,
    /// CONTROL, UNKNOWN and BYTE pieces, looked up first (SentencePiece's `PieceToId`).
    reserved: HashMap<Box<[u8]>, u32>,
    /// User-defined pieces: kept whole by the normaliser and by both algorithms.
    user_defined: Option<Trie>,
    charsmap: Option<CharsMap>,
    add_dummy_prefix: bool,
    remove_extra_whitespaces: bool,
    escape_whitespaces: bool,
    treat_whitespace_as_suffix: bool,
    byte_fallback: bool,
    /// The id of `<0xXX>` for each byte (only with byte fallback).
    byte_ids: Vec<u32>,
    unk_id: u32,
    bos_id: Option<u32>,
    eos_id: Option<u32>,
    pad_id: Option<u32>,
    unk_surface: String,
    /// Unigram: the lowest and highest NORMAL score, with SentencePiece's starting values.
    min_score: f32,
    max_score: f32,
    normalizer_name: String,
}

impl std::fmt::Debug for SentencePiece {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // The vocabulary itself (257,152 pieces for PaliGemma) is left out.
        f.debug_struct("SentencePiece")
            .field("algorithm", &self.algorithm())
            .field("pieces", &self.pieces.len())
            .field("normalizer", &self.normalizer_name)
            .field("byte_fallback", &self.byte_fallback)
            .field("bos_id", &self.bos_id)
            .finish_non_exhaustive()
    }
}

impl SentencePiece {
    /// Read a `.model` file. Errors name the file.
    pub fn from_file(path: &Path) -> Result<Self, PreprocessError> {
        let bytes = std::fs::read(path).map_err(|e| {
            PreprocessError::new(format!(
                "cannot read SentencePiece model {}: {e}",
                path.display()
            ))
        })?;
        Self::from_bytes(&bytes).map_err(|e| {
            PreprocessError::new(format!("SentencePiece model {}: {e}", path.display()))
        })
    }

    /// Parse a serialised `ModelProto` and check it as `SentencePieceProcessor::Load` does.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, PreprocessError> {
        let model = <proto::ModelProto as prost::Message>::decode(bytes)
            .map_err(|e| PreprocessError::new(format!("not a SentencePiece ModelProto ({e})")))?;
        Self::from_proto(&model)
    }

    /// Build from an already decoded proto.
    pub fn from_proto(model: &proto::ModelProto) -> Result<Self, PreprocessError> {
        let err = |m: String| PreprocessError::new(m);
        let trainer = model.trainer_spec.clone().unwrap_or_default();
        let normalizer = model.normalizer_spec.clone().unwrap_or_default();
        let algorithm = match trainer.model_type() {
            ModelType::Bpe => Algorithm::Bpe,
            ModelType::Unigram => Algorithm::Unigram,
            other => {
                return Err(err(format!(
                    "model type {other:?} is not supported (BPE and Unigram are)"
                )))
            }
        };
        if model.pieces.is_empty() {
            return Err(err("the model has no pieces".to_string()));
        }
        let byte_fallback = trainer.byte_fallback();

        // As `ModelInterface::InitializePieces`: every piece non-empty and unique within its
        // map, one unknown piece, byte pieces only with byte fallback and then all 256.
        let mut pieces = Vec::with_capacity(model.pieces.len());
        let mut normal = HashMap::new();
        let mut reserved = HashMap::new();
        let mut user_defined = Vec::new();
        let mut unk_id = None;
        let mut byte_ids = vec![u32::MAX; if byte_fallback { 256 } else { 0 }];
        for (i, p) in model.pieces.iter().enumerate() {
            let id = u32::try_from(i).map_err(|_| err("too many pieces".to_string()))?;
            let text = p.piece().to_string();
            if text.is_empty() {
                return Err(err(format!("piece {id} is empty")));
            }
            let kind = p.r#type();
            let is_normal = matches!(
                kind,
                PieceType::Normal | PieceType::UserDefined | PieceType::Unused
            );
            let map = if is_normal {
                &mut normal
            } else {
                &mut reserved
            };
            if map
                .insert(text.as_bytes().to_vec().into_boxed_slice(), id)
                .is_some()
            {
                return Err(err(format!("piece {text:?} is defined twice")));
            }
            match kind {
                PieceType::UserDefined => user_defined.push((text.as_bytes().to_vec(), id)),
                PieceType::Unknown if unk_id.replace(id).is_some() => {
                    return Err(err("more than one unknown piece".to_string()));
                }
                PieceType::Byte => {
                    if !byte_fallback {
                        return Err(err(format!(
                            "byte piece {text:?} although byte_fallback is false"
                        )));
                    }
                    let byte = piece_to_byte(&text)
                        .ok_or_else(|| err(format!("byte piece {text:?} is invalid")))?;
                    byte_ids[byte as usize] = id;
                }
                _ => {}
            }
            pieces.push(Piece {
                text,
                score: p.score(),
                kind,
            });
        }
        let unk_id = unk_id.ok_or_else(|| err("the model has no unknown piece".to_string()))?;
        if byte_ids.contains(&u32::MAX) {
            return Err(err(
                "byte_fallback is true but not all 256 byte pieces <0x00>..<0xFF> exist"
                    .to_string(),
            ));
        }

        let (mut min_score, mut max_score) = (f32::MAX, f32::MIN_POSITIVE);
        for p in pieces.iter().filter(|p| p.kind == PieceType::Normal) {
            min_score = min_score.min(p.score);
            max_score = max_score.max(p.score);
        }
        let segmenter = match algorithm {
            Algorithm::Unigram => {
                let keys: Vec<(Vec<u8>, u32)> =
                    normal.iter().map(|(k, &v)| (k.to_vec(), v)).collect();
                if keys.is_empty() {
                    return Err(err("the Unigram model has no pieces to segment with".into()));
                }
                Segmenter::Unigram(Trie::new(keys))
            }
            Algorithm::Bpe => Segmenter::Bpe,
        };
        let charsmap = match normalizer.precompiled_charsmap() {
            [] => None,
            blob => Some(CharsMap::new(blob)?),
        };

        let mut sp = Self {
            segmenter,
            normal,
            reserved,
            user_defined: (!user_defined.is_empty()).then(|| Trie::new(user_defined)),
            charsmap,
            add_dummy_prefix: normalizer.add_dummy_prefix(),
            remove_extra_whitespaces: normalizer.remove_extra_whitespaces(),
            escape_whitespaces: normalizer.escape_whitespaces(),
            treat_whitespace_as_suffix: trainer.treat_whitespace_as_suffix(),
            byte_fallback,
            byte_ids,
            unk_id,
            bos_id: None,
            eos_id: None,
            pad_id: None,
            unk_surface: trainer
                .unk_surface
                .clone()
                .unwrap_or_else(|| DEFAULT_UNK_SURFACE.to_string()),
            min_score,
            max_score,
            normalizer_name: normalizer.name().to_string(),
            pieces,
        };
        sp.bos_id = sp.control_piece(trainer.bos_piece.as_deref(), "<s>");
        sp.eos_id = sp.control_piece(trainer.eos_piece.as_deref(), "</s>");
        sp.pad_id = sp.control_piece(trainer.pad_piece.as_deref(), "<pad>");
        Ok(sp)
    }

    /// SentencePiece finds the specials by name (an empty name means the default one), and they
    /// count only as CONTROL pieces: `bos_id()` is -1 otherwise.
    fn control_piece(&self, name: Option<&str>, default: &str) -> Option<u32> {
        let name = name.filter(|n| !n.is_empty()).unwrap_or(default);
        let id = self.piece_to_id(name.as_bytes());
        (self.pieces[id as usize].kind == PieceType::Control).then_some(id)
    }

    /// The segmentation algorithm the model file names.
    pub fn algorithm(&self) -> Algorithm {
        match self.segmenter {
            Segmenter::Bpe => Algorithm::Bpe,
            Segmenter::Unigram(_) => Algorithm::Unigram,
        }
    }

    /// Number of pieces (the vocabulary size, every kind of piece included).
    pub fn vocab_size(&self) -> usize {
        self.pieces.len()
    }

    /// The BOS id if the model has a CONTROL piece of that name (PaliGemma: `<bos>`, 2).
    pub fn bos_id(&self) -> Option<u32> {
        self.bos_id
    }

    /// The EOS id if the model has a CONTROL piece of that name (PaliGemma: `<eos>`, 1).
    pub fn eos_id(&self) -> Option<u32> {
        self.eos_id
    }

    /// The padding id if the model has a CONTROL piece of that name (PaliGemma: `<pad>`, 0).
    pub fn pad_id(&self) -> Option<u32> {
        self.pad_id
    }

    /// The id of the UNKNOWN piece (every model has exactly one; PaliGemma: `<unk>`, 3).
    pub fn unk_id(&self) -> u32 {
        self.unk_id
    }

    /// The normaliser's name as the file records it (`identity` for PaliGemma).
    pub fn normalizer_name(&self) -> &str {
        &self.normalizer_name
    }

    /// The text of piece `id`, if there is one.
    pub fn id_to_piece(&self, id: u32) -> Option<&str> {
        self.pieces.get(id as usize).map(|p| p.text.as_str())
    }

    /// SentencePiece's `PieceToId`: reserved pieces first, then the others, else unknown.
    pub fn piece_to_id(&self, piece: &[u8]) -> u32 {
        self.reserved
            .get(piece)
            .or_else(|| self.normal.get(piece))
            .copied()
            .unwrap_or(self.unk_id)
    }

    /// The ids of `text` without BOS or EOS: `SentencePieceProcessor.encode(text)`.
    ///
    /// Errors only where SentencePiece does: when segmentation yields a CONTROL piece (a model
    /// with a one-character control piece that occurs in the text), which it cannot place.
    pub fn encode(&self, text: &str) -> Result<Vec<u32>, PreprocessError> {
        let normalized = self.normalize(text.as_bytes());
        if normalized.is_empty() {
            return Ok(Vec::new());
        }
        let segments = match &self.segmenter {
            Segmenter::Bpe => self.encode_bpe(&normalized),
            Segmenter::Unigram(trie) => self.encode_unigram(trie, &normalized),
        };
        let mut ids = Vec::with_capacity(segments.len());
        let mut prev_unk = false;
        for (piece, id) in segments {
            let kind = self.pieces[id as usize].kind;
            if kind == PieceType::Control {
                return Err(PreprocessError::new(format!(
                    "text contains the control piece {:?}, which SentencePiece cannot encode",
                    self.pieces[id as usize].text
                )));
            }
            let unk = kind == PieceType::Unknown;
            if unk && self.byte_fallback {
                ids.extend(piece.iter().map(|&b| self.byte_ids[b as usize]));
            } else if !(unk && prev_unk) {
                // A run of unknown pieces becomes one (without byte fallback).
                ids.push(id);
            }
            prev_unk = unk;
        }
        Ok(ids)
    }

    /// `SentencePieceProcessor.decode(ids)`: the text of the pieces, `▁` as spaces, byte
    /// pieces joined into UTF-8 (U+FFFD per invalid byte), CONTROL pieces dropped, unknown ones
    /// as `unk_surface`, and the leading space the dummy prefix added taken off. Ids out of range
    /// are an error, as there.
    pub fn decode(&self, ids: &[u32]) -> Result<String, PreprocessError> {
        let mut text: Vec<u8> = Vec::new();
        let mut bytes: Vec<u8> = Vec::new();
        // Whether the next piece may still lose a leading `▁` (the dummy prefix, or any leading
        // whitespace when extra whitespace is removed), and whether a piece already lost one.
        let mut is_bos_ws = true;
        let mut bos_ws_seen = false;
        let strip_leading = self.add_dummy_prefix || self.remove_extra_whitespaces;
        for &id in ids {
            let piece = self.pieces.get(id as usize).ok_or_else(|| {
                PreprocessError::new(format!(
                    "token id {id} is out of range (vocabulary of {})",
                    self.pieces.len()
                ))
            })?;
            if piece.kind == PieceType::Byte {
                bytes.push(piece_to_byte(&piece.text).unwrap_or(0));
                continue;
            }
            flush_bytes(&mut bytes, &mut text);
            if bos_ws_seen || !text.is_empty() {
                is_bos_ws = false;
            }
            bos_ws_seen = false;
            match piece.kind {
                PieceType::Control => {}
                PieceType::Unknown => text.extend_from_slice(self.unk_surface.as_bytes()),
                _ => {
                    let mut p = piece.text.as_bytes();
                    if is_bos_ws && strip_leading {
                        if let Some(rest) = p.strip_prefix(SPACE_SYMBOL) {
                            p = rest;
                            bos_ws_seen = !self.remove_extra_whitespaces;
                        }
                    }
                    replace_space_symbol(p, &mut text);
                }
            }
        }
        flush_bytes(&mut bytes, &mut text);
        // Only valid UTF-8 went in (pieces are strings, byte runs were validated): nothing is lost.
        Ok(String::from_utf8_lossy(&text).into_owned())
    }

    /// `normalizer::Normalizer::Normalize`, without the offsets.
    fn normalize(&self, mut input: &[u8]) -> Vec<u8> {
        let mut out = Vec::with_capacity(input.len() * 3);
        if input.is_empty() {
            return out;
        }
        if self.remove_extra_whitespaces {
            while !input.is_empty() {
                let (piece, consumed) = self.normalize_prefix(input);
                if piece != b" " {
                    break;
                }
                input = &input[consumed..];
            }
            if input.is_empty() {
                return out;
            }
        }
        let space: &[u8] = if self.escape_whitespaces {
            SPACE_SYMBOL
        } else {
            b" "
        };
        if !self.treat_whitespace_as_suffix && self.add_dummy_prefix {
            out.extend_from_slice(space);
        }
        let mut is_prev_space = self.remove_extra_whitespaces;
        while !input.is_empty() {
            let (mut piece, consumed) = self.normalize_prefix(input);
            // After a space, further spaces are dropped (only when collapsing whitespace:
            // otherwise `is_prev_space` is always false here).
            while is_prev_space && piece.first() == Some(&b' ') {
                piece = &piece[1..];
            }
            if !piece.is_empty() {
                for &b in piece {
                    if b == b' ' && self.escape_whitespaces {
                        out.extend_from_slice(SPACE_SYMBOL);
                    } else {
                        out.push(b);
                    }
                }
                is_prev_space = piece.last() == Some(&b' ');
            }
            input = &input[consumed..];
            if !self.remove_extra_whitespaces {
                is_prev_space = false;
            }
        }
        if self.remove_extra_whitespaces {
            while out.ends_with(space) {
                out.truncate(out.len() - space.len());
            }
        }
        if self.treat_whitespace_as_suffix && self.add_dummy_prefix {
            out.extend_from_slice(space);
        }
        out
    }

    /// `Normalizer::NormalizePrefix`: the replacement for the start of `input` and how many
    /// bytes it replaces. User-defined pieces pass unchanged, then the charsmap's longest rule,
    /// else one character (an invalid UTF-8 byte becomes U+FFFD).
    fn normalize_prefix<'a>(&'a self, input: &'a [u8]) -> (&'a [u8], usize) {
        if let Some(trie) = &self.user_defined {
            if let Some((len, _)) = trie.longest_prefix(input) {
                return (&input[..len], len);
            }
        }
        if let Some(map) = &self.charsmap {
            if let Some((len, replacement)) = map.longest_rule(input) {
                return (replacement, len);
            }
        }
        match valid_char_len(input) {
            Some(len) => (&input[..len], len),
            None => ("\u{FFFD}".as_bytes(), 1),
        }
    }

    /// `PrefixMatcher::PrefixMatch` over the user-defined pieces: the length of the longest one
    /// at the start of `text` (and true), else of one character (and false).
    fn user_defined_prefix(&self, text: &[u8]) -> (usize, bool) {
        if let Some((len, _)) = self
            .user_defined
            .as_ref()
            .and_then(|t| t.longest_prefix(text))
        {
            return (len, true);
        }
        (one_char_len(text), false)
    }

    /// `bpe::Model::SampleEncode` without dropout: start from characters (user-defined pieces
    /// whole and frozen), and repeatedly join the adjacent pair whose joined text is a piece with
    /// the best score, the leftmost on ties; then split UNUSED pieces back into the pair they
    /// were made of.
    fn encode_bpe<'a>(&self, text: &'a [u8]) -> Vec<(&'a [u8], u32)> {
        #[derive(Clone, Copy)]
        struct Symbol {
            start: usize,
            len: usize,
            prev: Option<usize>,
            next: Option<usize>,
            frozen: bool,
        }
        let mut symbols: Vec<Symbol> = Vec::with_capacity(text.len());
        let mut pos = 0;
        while pos < text.len() {
            let (len, frozen) = self.user_defined_prefix(&text[pos..]);
            let index = symbols.len();
            symbols.push(Symbol {
                start: pos,
                len,
                prev: index.checked_sub(1),
                next: (pos + len < text.len()).then_some(index + 1),
                frozen,
            });
            pos += len;
        }

        let mut agenda: std::collections::BinaryHeap<BpePair> = std::collections::BinaryHeap::new();
        // Joined text -> its two halves, for UNUSED pieces; the last pair recorded wins, as in
        // SentencePiece's `rev_merge` map.
        let mut rev_merge: HashMap<&'a [u8], (&'a [u8], &'a [u8])> = HashMap::new();
        let mut add_pair =
            |symbols: &[Symbol],
             left: Option<usize>,
             right: Option<usize>,
             agenda: &mut std::collections::BinaryHeap<BpePair>| {
                let (Some(l), Some(r)) = (left, right) else {
                    return;
                };
                let (ls, rs) = (symbols[l], symbols[r]);
                if ls.frozen || rs.frozen {
                    return;
                }
                let joined = &text[ls.start..ls.start + ls.len + rs.len];
                let Some(&id) = self.normal.get(joined) else {
                    return;
                };
                let piece = &self.pieces[id as usize];
                agenda.push(BpePair {
                    score: piece.score,
                    left: l,
                    right: r,
                    size: joined.len(),
                });
                if piece.kind == PieceType::Unused {
                    rev_merge.insert(
                        joined,
                        (
                            &text[ls.start..ls.start + ls.len],
                            &text[rs.start..rs.start + rs.len],
                        ),
                    );
                }
            };
        for i in 1..symbols.len() {
            add_pair(&symbols, Some(i - 1), Some(i), &mut agenda);
        }
        while let Some(top) = agenda.pop() {
            let (l, r) = (symbols[top.left], symbols[top.right]);
            // Stale: one side was joined into something else since this pair was queued.
            if l.len == 0 || r.len == 0 || l.len + r.len != top.size {
                continue;
            }
            symbols[top.left].len += r.len;
            symbols[top.left].next = r.next;
            if let Some(n) = r.next {
                symbols[n].prev = Some(top.left);
            }
            symbols[top.right].len = 0;
            add_pair(
                &symbols,
                symbols[top.left].prev,
                Some(top.left),
                &mut agenda,
            );
            add_pair(
                &symbols,
                Some(top.left),
                symbols[top.left].next,
                &mut agenda,
            );
        }

        let mut out = Vec::new();
        let mut index = if symbols.is_empty() { None } else { Some(0) };
        while let Some(i) = index {
            let s = symbols[i];
            self.resegment(&text[s.start..s.start + s.len], &rev_merge, &mut out);
            index = s.next;
        }
        out
    }

    fn resegment<'a>(
        &self,
        piece: &'a [u8],
        rev_merge: &HashMap<&'a [u8], (&'a [u8], &'a [u8])>,
        out: &mut Vec<(&'a [u8], u32)>,
    ) {
        let id = self.piece_to_id(piece);
        if self.pieces[id as usize].kind == PieceType::Unused {
            if let Some(&(left, right)) = rev_merge.get(piece) {
                self.resegment(left, rev_merge, out);
                self.resegment(right, rev_merge, out);
                return;
            }
        }
        out.push((piece, id));
    }

    /// `unigram::Model::EncodeOptimized`: Viterbi over every piece starting at every character,
    /// an unknown character where no one-character piece covers it. The arithmetic types are
    /// SentencePiece's: best path scores are stored as f32, a piece's candidate is compared in
    /// f64 (its score is promoted, and user-defined pieces score `len * max_score - 0.1` in f64),
    /// and an unknown character's candidate is all f32.
    fn encode_unigram<'a>(&self, trie: &Trie, text: &'a [u8]) -> Vec<(&'a [u8], u32)> {
        #[derive(Clone, Copy)]
        struct Best {
            id: u32,
            score: f32,
            start: Option<usize>,
        }
        let size = text.len();
        let unk_score = self.min_score - UNK_PENALTY;
        let mut best = vec![
            Best {
                id: self.unk_id,
                score: 0.0,
                start: None,
            };
            size + 1
        ];
        let mut start = 0;
        while start < size {
            let till_here = best[start].score;
            let mblen = one_char_len(&text[start..]);
            let mut has_single_node = false;
            trie.for_each_prefix(&text[start..], |len, id| {
                let piece = &self.pieces[id as usize];
                if piece.kind == PieceType::Unused {
                    return;
                }
                let score: f64 = if piece.kind == PieceType::UserDefined {
                    f64::from(len as f32 * self.max_score) - 0.1
                } else {
                    f64::from(piece.score)
                };
                let candidate = score + f64::from(till_here);
                let target = &mut best[start + len];
                if target.start.is_none() || candidate > f64::from(target.score) {
                    *target = Best {
                        id,
                        score: candidate as f32,
                        start: Some(start),
                    };
                }
                if len == mblen {
                    has_single_node = true;
                }
            });
            if !has_single_node {
                let candidate = unk_score + till_here;
                let target = &mut best[start + mblen];
                if target.start.is_none() || candidate > target.score {
                    *target = Best {
                        id: self.unk_id,
                        score: candidate,
                        start: Some(start),
                    };
                }
            }
            start += mblen;
        }
        let mut out = Vec::new();
        let mut end = size;
        while end > 0 {
            let node = best[end];
            // Every end reached from 0 by whole characters has a node; `start` is set there.
            let begin = node.start.unwrap_or(0);
            out.push((&text[begin..end], node.id));
            end = begin;
        }
        out.reverse();
        out
    }
}

/// A BPE candidate pair. The heap pops the highest score, then the lowest left index (the order
/// of SentencePiece's agenda). Scores compare as C++ floats do: -0.0 equals 0.0.
#[derive(Clone, Copy, Debug)]
struct BpePair {
    score: f32,
    left: usize,
    right: usize,
    size: usize,
}

impl PartialEq for BpePair {
    fn eq(&self, other: &Self) -> bool {
        self.cmp(other) == std::cmp::Ordering::Equal
    }
}

impl Eq for BpePair {}

impl PartialOrd for BpePair {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}

impl Ord for BpePair {
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        self.score
            .partial_cmp(&other.score)
            .unwrap_or(std::cmp::Ordering::Equal)
            .then_with(|| other.left.cmp(&self.left))
    }
}

/// `<0xXX>` (upper-case hex, as SentencePiece writes them) to its byte.
fn piece_to_byte(piece: &str) -> Option<u8> {
    let hex = piece.strip_prefix("<0x")?.strip_suffix('>')?;
    if hex.len() != 2
        || !hex
            .bytes()
            .all(|b| b.is_ascii_digit() || (b'A'..=b'F').contains(&b))
    {
        return None;
    }
    u8::from_str_radix(hex, 16).ok()
}

/// SentencePiece's `OneCharLen`: the length a UTF-8 lead byte announces, at most what is left.
fn one_char_len(text: &[u8]) -> usize {
    let len = match text.first() {
        Some(&b) if b >= 0xF0 => 4,
        Some(&b) if b >= 0xE0 => 3,
        Some(&b) if b >= 0xC0 => 2,
        _ => 1,
    };
    len.min(text.len())
}

/// The length of the valid UTF-8 character at the start of `text`, if there is one
/// (`IsValidDecodeUTF8`: overlong forms, surrogates and code points past U+10FFFF are invalid,
/// as in Rust).
fn valid_char_len(text: &[u8]) -> Option<usize> {
    let len = match *text.first()? {
        b if b < 0x80 => 1,
        b if b & 0xE0 == 0xC0 => 2,
        b if b & 0xF0 == 0xE0 => 3,
        b if b & 0xF8 == 0xF0 => 4,
        _ => return None,
    };
    let c = text.get(..len)?;
    std::str::from_utf8(c).is_ok().then_some(len)
}

/// Append `piece` with every `▁` written as a space.
fn replace_space_symbol(mut piece: &[u8], out: &mut Vec<u8>) {
    while let Some(at) = piece.windows(3).position(|w| w == SPACE_SYMBOL) {
        out.extend_from_slice(&piece[..at]);
        out.push(b' ');
        piece = &piece[at + 3..];
    }
    out.extend_from_slice(piece);
}

/// Decode a run of byte pieces: each valid UTF-8 character as itself, each other byte as U+FFFD.
fn flush_bytes(bytes: &mut Vec<u8>, out: &mut Vec<u8>) {
    let mut rest = &bytes[..];
    while !rest.is_empty() {
        match valid_char_len(rest) {
            Some(len) => {
                out.extend_from_slice(&rest[..len]);
                rest = &rest[len..];
            }
            None => {
                out.extend_from_slice("\u{FFFD}".as_bytes());
                rest = &rest[1..];
            }
        }
    }
    bytes.clear();
}

/// A byte trie over a fixed key set, children stored contiguously and sorted by byte.
#[derive(Clone, Debug)]
struct Trie {
    nodes: Vec<TrieNode>,
}

#[derive(Clone, Copy, Debug)]
struct TrieNode {
    label: u8,
    /// The id of the key ending here, or `u32::MAX`.
    value: u32,
    first_child: u32,
    children: u32,
}

impl Trie {
    fn new(mut keys: Vec<(Vec<u8>, u32)>) -> Self {
        keys.sort_unstable();
        let mut nodes = vec![TrieNode {
            label: 0,
            value: u32::MAX,
            first_child: 0,
            children: 0,
        }];
        // Breadth first: each node's children are appended together, so they are contiguous.
        // All keys in `lo..hi` share their first `depth` bytes; the one that ends there (if any)
        // sorts first.
        let mut queue = VecDeque::from([(0usize, 0usize, keys.len(), 0usize)]);
        while let Some((node, mut lo, hi, depth)) = queue.pop_front() {
            if lo < hi && keys[lo].0.len() == depth {
                nodes[node].value = keys[lo].1;
                lo += 1;
            }
            let first = nodes.len();
            let mut i = lo;
            while i < hi {
                let b = keys[i].0[depth];
                let mut j = i + 1;
                while j < hi && keys[j].0[depth] == b {
                    j += 1;
                }
                queue.push_back((nodes.len(), i, j, depth + 1));
                nodes.push(TrieNode {
                    label: b,
                    value: u32::MAX,
                    first_child: 0,
                    children: 0,
                });
                i = j;
            }
            nodes[node].first_child = first as u32;
            nodes[node].children = (nodes.len() - first) as u32;
        }
        Self { nodes }
    }

    fn child(&self, node: usize, b: u8) -> Option<usize> {
        let n = self.nodes[node];
        let first = n.first_child as usize;
        let children = &self.nodes[first..first + n.children as usize];
        children
            .binary_search_by_key(&b, |c| c.label)
            .ok()
            .map(|i| first + i)
    }

    /// Calls `f(length, id)` for every key that is a prefix of `text`, shortest first.
    fn for_each_prefix(&self, text: &[u8], mut f: impl FnMut(usize, u32)) {
        let mut node = 0;
        for (i, &b) in text.iter().enumerate() {
            match self.child(node, b) {
                Some(c) => node = c,
                None => return,
            }
            let value = self.nodes[node].value;
            if value != u32::MAX {
                f(i + 1, value);
            }
        }
    }

    /// The longest key that is a prefix of `text`: (length, id).
    fn longest_prefix(&self, text: &[u8]) -> Option<(usize, u32)> {
        let mut longest = None;
        self.for_each_prefix(text, |len, id| longest = Some((len, id)));
        longest
    }
}

/// A precompiled charsmap: `<u32 LE trie size><Darts double-array trie><NUL-separated
/// replacement strings>`, the trie mapping each rule's source bytes to an offset into the strings.
#[derive(Clone, Debug)]
struct CharsMap {
    units: Vec<u32>,
    normalized: Vec<u8>,
}

impl CharsMap {
    fn new(blob: &[u8]) -> Result<Self, PreprocessError> {
        let broken = || PreprocessError::new("the normaliser's precompiled charsmap is broken");
        let size_bytes: [u8; 4] = blob
            .get(..4)
            .ok_or_else(broken)?
            .try_into()
            .map_err(|_| broken())?;
        let trie_size = u32::from_le_bytes(size_bytes) as usize;
        if blob.len() <= 4 || trie_size >= blob.len() || trie_size < 4 {
            return Err(broken());
        }
        let trie = blob.get(4..4 + trie_size).ok_or_else(broken)?;
        let units = trie
            .chunks_exact(4)
            .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        Ok(Self {
            units,
            normalized: blob[4 + trie_size..].to_vec(),
        })
    }

    /// Darts' `commonPrefixSearch`, keeping the longest match: (source length, replacement).
    fn longest_rule(&self, text: &[u8]) -> Option<(usize, &[u8])> {
        // Unit layout (darts-clone): bit 8 has_leaf, bits 0..8 label (bit 31 set on leaves),
        // bits 10.. offset, shifted left by 8 more when bit 9 is set; a leaf's value is bits 0..31.
        let offset = |u: u32| ((u >> 10) << ((u & (1 << 9)) >> 6)) as usize;
        let label = |u: u32| u & ((1 << 31) | 0xFF);
        let mut node = offset(*self.units.first()?);
        let mut longest = None;
        for (i, &b) in text.iter().enumerate() {
            node ^= b as usize;
            let unit = *self.units.get(node)?;
            if label(unit) != b as u32 {
                break;
            }
            node ^= offset(unit);
            if (unit >> 8) & 1 == 1 {
                let value = (*self.units.get(node)? & ((1 << 31) - 1)) as usize;
                longest = Some((i + 1, value));
            }
        }
        let (len, value) = longest?;
        let tail = self.normalized.get(value..).unwrap_or(&[]);
        let end = tail.iter().position(|&b| b == 0).unwrap_or(tail.len());
        Some((len, &tail[..end]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proto::{ModelProto, NormalizerSpec, SentencePiece as P, TrainerSpec};

    fn piece(text: &str, score: f32, kind: PieceType) -> P {
        P {
            piece: Some(text.to_string()),
            score: Some(score),
            r#type: Some(kind as i32),
        }
    }

    /// A hand-made model: specials as PaliGemma's, then `extra`, then (optionally) 256 bytes.
    fn model(algorithm: ModelType, extra: &[(&str, f32, PieceType)], bytes: bool) -> ModelProto {
        let mut pieces = vec![
            piece("<pad>", 0.0, PieceType::Control),
            piece("<eos>", 0.0, PieceType::Control),
            piece("<bos>", 0.0, PieceType::Control),
            piece("<unk>", 0.0, PieceType::Unknown),
        ];
        pieces.extend(extra.iter().map(|&(t, s, k)| piece(t, s, k)));
        if bytes {
            pieces
                .extend((0..=255u8).map(|b| piece(&format!("<0x{b:02X}>"), 0.0, PieceType::Byte)));
        }
        ModelProto {
            pieces,
            trainer_spec: Some(TrainerSpec {
                model_type: Some(algorithm as i32),
                byte_fallback: Some(bytes),
                bos_piece: Some("<bos>".into()),
                eos_piece: Some("<eos>".into()),
                pad_piece: Some("<pad>".into()),
                unk_piece: Some("<unk>".into()),
                ..Default::default()
            }),
            normalizer_spec: Some(NormalizerSpec {
                name: Some("identity".into()),
                add_dummy_prefix: Some(false),
                remove_extra_whitespaces: Some(false),
                ..Default::default()
            }),
            denormalizer_spec: None,
        }
    }

    fn pieces_of<'a>(sp: &'a SentencePiece, ids: &[u32]) -> Vec<&'a str> {
        ids.iter().map(|&i| sp.id_to_piece(i).unwrap()).collect()
    }

    #[test]
    fn bpe_joins_best_scored_pair_first_and_leftmost_on_ties() {
        use PieceType::Normal as N;
        // "ab" scores best, so "abc" is ab+c even though "bc" exists; "aa" ties everywhere, so
        // "aaa" joins the leftmost pair.
        let m = model(
            ModelType::Bpe,
            &[
                ("a", -1.0, N),
                ("b", -1.0, N),
                ("c", -1.0, N),
                ("ab", -2.0, N),
                ("bc", -3.0, N),
                ("aa", -4.0, N),
            ],
            false,
        );
        let sp = SentencePiece::from_proto(&m).unwrap();
        assert_eq!(pieces_of(&sp, &sp.encode("abc").unwrap()), ["ab", "c"]);
        assert_eq!(pieces_of(&sp, &sp.encode("aaa").unwrap()), ["aa", "a"]);
        assert_eq!(pieces_of(&sp, &sp.encode("bc").unwrap()), ["bc"]);
        // Without byte fallback a run of unknown characters is one <unk>.
        assert_eq!(sp.encode("xyza").unwrap(), [sp.unk_id(), 4]);
        assert_eq!(sp.bos_id(), Some(2));
        assert_eq!(sp.eos_id(), Some(1));
        assert_eq!(sp.pad_id(), Some(0));
        assert_eq!(
            sp.decode(&sp.encode("xyza").unwrap()).unwrap(),
            " \u{2047} a"
        );
    }

    #[test]
    fn byte_fallback_spells_unknown_characters_in_utf8_bytes() {
        let m = model(ModelType::Unigram, &[("a", -1.0, PieceType::Normal)], true);
        let sp = SentencePiece::from_proto(&m).unwrap();
        let byte = |b: u8| sp.piece_to_id(format!("<0x{b:02X}>").as_bytes());
        let ids = sp.encode("aé☕").unwrap();
        let expected: Vec<u32> = std::iter::once(4).chain("é☕".bytes().map(byte)).collect();
        assert_eq!(ids, expected);
        assert_eq!(sp.decode(&ids).unwrap(), "aé☕");
        // A stray byte piece decodes to U+FFFD, and a control piece to nothing.
        assert_eq!(sp.decode(&[2, byte(0xE9), 4]).unwrap(), "\u{FFFD}a");
        assert!(sp.decode(&[99_999]).is_err());
    }

    #[test]
    fn user_defined_pieces_stay_whole() {
        use PieceType::{Normal as N, UserDefined as U};
        for algorithm in [ModelType::Bpe, ModelType::Unigram] {
            let m = model(
                algorithm,
                &[
                    ("<loc0001>", 0.0, U),
                    ("<", -1.0, N),
                    ("l", -1.0, N),
                    ("<l", -0.5, N),
                ],
                true,
            );
            let sp = SentencePiece::from_proto(&m).unwrap();
            let ids = sp.encode("<loc0001><l").unwrap();
            assert_eq!(pieces_of(&sp, &ids), ["<loc0001>", "<l"], "{algorithm:?}");
        }
    }

    #[test]
    fn malformed_models_are_rejected_with_the_reason() {
        let e = SentencePiece::from_bytes(b"{\"model\": {}}")
            .unwrap_err()
            .to_string();
        assert!(e.contains("not a SentencePiece ModelProto"), "{e}");
        let mut m = model(ModelType::Bpe, &[], true);
        m.pieces.pop();
        let e = SentencePiece::from_proto(&m).unwrap_err().to_string();
        assert!(e.contains("256 byte pieces"), "{e}");
        let mut m = model(ModelType::Bpe, &[("a", 0.0, PieceType::Normal)], false);
        m.pieces.push(piece("a", 0.0, PieceType::Normal));
        let e = SentencePiece::from_proto(&m).unwrap_err().to_string();
        assert!(e.contains("defined twice"), "{e}");
        let mut m = model(ModelType::Bpe, &[], false);
        m.pieces.retain(|p| p.r#type() != PieceType::Unknown);
        let e = SentencePiece::from_proto(&m).unwrap_err().to_string();
        assert!(e.contains("no unknown piece"), "{e}");
        let m = model(ModelType::Word, &[], false);
        let e = SentencePiece::from_proto(&m).unwrap_err().to_string();
        assert!(e.contains("not supported"), "{e}");
    }

    #[test]
    fn trie_finds_every_prefix_and_the_longest() {
        let trie = Trie::new(vec![
            (b"a".to_vec(), 1),
            (b"ab".to_vec(), 2),
            (b"abcd".to_vec(), 3),
            (b"b".to_vec(), 4),
        ]);
        let mut found = Vec::new();
        trie.for_each_prefix(b"abcde", |len, id| found.push((len, id)));
        assert_eq!(found, [(1, 1), (2, 2), (4, 3)]);
        assert_eq!(trie.longest_prefix(b"abc"), Some((2, 2)));
        assert_eq!(trie.longest_prefix(b"c"), None);
    }

    #[test]
    fn one_char_len_follows_lead_bytes() {
        assert_eq!(one_char_len("é".as_bytes()), 2);
        assert_eq!(one_char_len("☕".as_bytes()), 3);
        assert_eq!(one_char_len("🤖".as_bytes()), 4);
        assert_eq!(one_char_len(&[0xF0, 0x9F]), 2);
        assert_eq!(valid_char_len(&[0xC0, 0x80]), None);
        assert_eq!(valid_char_len(&[0xED, 0xA0, 0x80]), None);
        assert_eq!(valid_char_len("\u{FFFD}".as_bytes()), Some(3));
    }
}
