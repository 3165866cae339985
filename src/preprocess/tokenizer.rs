//! Prompt tokenisation the PaliGemma way (BOS first, no EOS, no padding in the output), and a
//! small deterministic tokenizer for the built-in demo model.
//!
//! Two file formats load: a Hugging Face `tokenizer.json`, and a SentencePiece `.model` such as
//! openpi's `paligemma_tokenizer.model` (read by [`super::sentencepiece`], which encodes exactly as
//! the `sentencepiece` library does).

use std::collections::HashMap;
use std::path::Path;
use std::sync::{Arc, Mutex};

use tokenizers::decoders::byte_fallback::ByteFallback;
use tokenizers::decoders::fuse::Fuse;
use tokenizers::decoders::sequence::Sequence as DecoderSequence;
use tokenizers::models::unigram::Unigram;
use tokenizers::normalizers::replace::Replace;
use tokenizers::pre_tokenizers::metaspace::{Metaspace, PrependScheme};
use tokenizers::{AddedToken, DecoderWrapper, Tokenizer};

use super::error::PreprocessError;
use super::prompt::{clean_task, pi05_prompt_segments, PromptFormat};
use super::sentencepiece::SentencePiece;

/// The BOS token as PaliGemma's `tokenizer.json` (and the demo tokenizer) spell it.
pub const BOS_TOKEN: &str = "<bos>";

/// The formats [`PromptTokenizer::from_file`] reads, for its error messages.
const ACCEPTED_FORMATS: &str = "a Hugging Face `tokenizer.json`, or a SentencePiece `.model` such \
     as openpi's `paligemma_tokenizer.model`";

/// What encodes the text.
enum Backend {
    /// A Hugging Face tokenizer (`tokenizer.json`, or built in code like the demo one).
    Hf(Box<Tokenizer>),
    /// A SentencePiece model read from its `.model` file.
    SentencePiece(Box<SentencePiece>),
}

/// A tokenizer plus the rules of the pi0.5 prompt.
pub struct PromptTokenizer {
    backend: Backend,
    bos_id: u32,
    max_len: usize,
    /// Tokens of recently seen segments. A robot sends the same task text with every request
    /// (several times a second for a whole episode), and encoding is deterministic, so the
    /// tokenizer's work (a fifth of a `tiny` request's preprocessing) is done once per text.
    cache: Mutex<HashMap<String, Arc<[u32]>>>,
}

/// Segments remembered before the cache starts over. Texts that change with every request (the
/// discretised state of a pi0.5 prompt) would otherwise grow it without bound.
const CACHED_SEGMENTS: usize = 1024;
/// Longer segments are encoded every time: a cache of long, one-off texts saves nothing.
const CACHED_SEGMENT_BYTES: usize = 1024;

impl std::fmt::Debug for PromptTokenizer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let format = match self.backend {
            Backend::Hf(_) => "tokenizer.json",
            Backend::SentencePiece(_) => "sentencepiece",
        };
        f.debug_struct("PromptTokenizer")
            .field("format", &format)
            .field("bos_id", &self.bos_id)
            .field("max_len", &self.max_len)
            .finish_non_exhaustive()
    }
}

impl PromptTokenizer {
    /// Load a tokenizer file: a SentencePiece model if the name ends in `.model` or the bytes are
    /// not JSON but parse as a SentencePiece `ModelProto`, else a Hugging Face `tokenizer.json`.
    /// `max_len` is the model's token budget (200 for pi0.5), BOS included.
    pub fn from_file(path: &Path, max_len: usize) -> Result<Self, PreprocessError> {
        let named_model = path
            .extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("model"));
        if named_model {
            // The reader's errors already name the file.
            let model = SentencePiece::from_file(path).map_err(|e| {
                PreprocessError::new(format!("{e} (accepted tokenizers: {ACCEPTED_FORMATS})"))
            })?;
            return Self::from_sentencepiece(model, max_len)
                .map_err(|e| PreprocessError::new(format!("tokenizer {}: {e}", path.display())));
        }
        let bytes = std::fs::read(path).map_err(|e| {
            PreprocessError::new(format!("cannot read tokenizer {}: {e}", path.display()))
        })?;
        let looks_like_json = bytes
            .iter()
            .find(|b| !b.is_ascii_whitespace())
            .is_some_and(|&b| b == b'{');
        if !looks_like_json {
            // A SentencePiece model under another name; anything else gets the JSON parser's
            // error below, with both formats named.
            if let Ok(model) = SentencePiece::from_bytes(&bytes) {
                return Self::from_sentencepiece(model, max_len).map_err(|e| {
                    PreprocessError::new(format!("tokenizer {}: {e}", path.display()))
                });
            }
        }
        let tokenizer = Tokenizer::from_bytes(&bytes).map_err(|e| {
            PreprocessError::new(format!(
                "cannot load tokenizer {}: neither a tokenizer.json ({e}) nor a SentencePiece \
                 model (accepted tokenizers: {ACCEPTED_FORMATS})",
                path.display()
            ))
        })?;
        Self::from_tokenizer(tokenizer, max_len)
            .map_err(|e| PreprocessError::new(format!("tokenizer {}: {e}", path.display())))
    }

    fn check_max_len(max_len: usize) -> Result<(), PreprocessError> {
        if max_len < 2 {
            return Err(PreprocessError::new(format!(
                "max prompt length must be at least 2 (BOS and one token), found {max_len}"
            )));
        }
        Ok(())
    }

    /// Wrap an already built tokenizer (the demo one, for instance).
    pub fn from_tokenizer(tokenizer: Tokenizer, max_len: usize) -> Result<Self, PreprocessError> {
        Self::check_max_len(max_len)?;
        let bos_id = tokenizer.token_to_id(BOS_TOKEN).ok_or_else(|| {
            PreprocessError::new(format!("vocabulary has no `{BOS_TOKEN}` token"))
        })?;
        Ok(Self::new(Backend::Hf(Box::new(tokenizer)), bos_id, max_len))
    }

    /// Wrap a SentencePiece model. BOS is the model's own BOS piece (PaliGemma: `<bos>`, id 2),
    /// as `encode(text, add_bos=True)` adds it.
    pub fn from_sentencepiece(
        model: SentencePiece,
        max_len: usize,
    ) -> Result<Self, PreprocessError> {
        Self::check_max_len(max_len)?;
        let bos_id = model.bos_id().ok_or_else(|| {
            PreprocessError::new("the SentencePiece model has no BOS control piece".to_string())
        })?;
        Ok(Self::new(
            Backend::SentencePiece(Box::new(model)),
            bos_id,
            max_len,
        ))
    }

    fn new(backend: Backend, bos_id: u32, max_len: usize) -> Self {
        Self {
            backend,
            bos_id,
            max_len,
            cache: Mutex::new(HashMap::new()),
        }
    }

    /// The tokens of `text` alone (no BOS), straight from the backend.
    fn encode_uncached(&self, text: &str) -> Result<Vec<u32>, PreprocessError> {
        match &self.backend {
            Backend::Hf(t) => t
                .encode(text, false)
                .map(|enc| enc.get_ids().to_vec())
                .map_err(|e| PreprocessError::new(format!("cannot tokenise prompt: {e}"))),
            Backend::SentencePiece(sp) => sp
                .encode(text)
                .map_err(|e| PreprocessError::new(format!("cannot tokenise prompt: {e}"))),
        }
    }

    /// The tokens of one segment (no BOS), from the cache when seen before.
    fn segment_ids(&self, segment: &str) -> Result<Arc<[u32]>, PreprocessError> {
        let cacheable = segment.len() <= CACHED_SEGMENT_BYTES;
        if cacheable {
            if let Some(ids) = self.lock_cache().get(segment) {
                return Ok(ids.clone());
            }
        }
        let ids: Arc<[u32]> = self.encode_uncached(segment)?.into();
        if cacheable {
            let mut cache = self.lock_cache();
            if cache.len() >= CACHED_SEGMENTS {
                cache.clear();
            }
            cache.insert(segment.to_string(), ids.clone());
        }
        Ok(ids)
    }

    fn lock_cache(&self) -> std::sync::MutexGuard<'_, HashMap<String, Arc<[u32]>>> {
        // The map holds only finished entries, so one left by a panicking thread is still valid.
        self.cache.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// The id put before every prompt.
    pub fn bos_id(&self) -> u32 {
        self.bos_id
    }

    /// The token budget of a prompt, BOS included.
    pub fn max_len(&self) -> usize {
        self.max_len
    }

    /// Number of ids the tokenizer can produce (added tokens included).
    pub fn vocab_size(&self) -> usize {
        match &self.backend {
            Backend::Hf(t) => t.get_vocab_size(true),
            Backend::SentencePiece(sp) => sp.vocab_size(),
        }
    }

    /// The Hugging Face tokenizer, when that is what was loaded.
    pub fn hf_tokenizer(&self) -> Option<&Tokenizer> {
        match &self.backend {
            Backend::Hf(t) => Some(t),
            Backend::SentencePiece(_) => None,
        }
    }

    /// The SentencePiece model, when that is what was loaded.
    pub fn sentencepiece(&self) -> Option<&SentencePiece> {
        match &self.backend {
            Backend::Hf(_) => None,
            Backend::SentencePiece(sp) => Some(sp),
        }
    }

    /// BOS followed by the tokens of `text`: SentencePiece's `encode(text, add_bos=True)`.
    ///
    /// The tokenizer's own post-processor is bypassed (`add_special_tokens = false`) and BOS is
    /// prepended here, so a `tokenizer.json` whose template already adds `<bos>` (PaliGemma's
    /// does) still yields exactly one. Errors if the text is empty or the result exceeds `max_len`
    /// (openpi truncates with a warning; a server should say so instead of silently dropping the
    /// end of the prompt, which holds the state and `Action:`).
    pub fn encode(&self, text: &str) -> Result<Vec<u32>, PreprocessError> {
        self.encode_segments(&[text])
    }

    /// BOS, then each segment encoded on its own and concatenated: openpi's no-state prompt is
    /// `encode(task, add_bos=True) + encode("\n")`, i.e. `encode_segments(&[task, "\n"])`.
    pub fn encode_segments<S: AsRef<str>>(
        &self,
        segments: &[S],
    ) -> Result<Vec<u32>, PreprocessError> {
        if segments.iter().all(|s| s.as_ref().trim().is_empty()) {
            return Err(PreprocessError::new("prompt is empty".to_string()));
        }
        let mut ids = vec![self.bos_id];
        for segment in segments {
            ids.extend_from_slice(&self.segment_ids(segment.as_ref())?);
        }
        if ids.len() > self.max_len {
            return Err(PreprocessError::new(format!(
                "prompt is {} tokens (BOS included), longer than the model's maximum of {}",
                ids.len(),
                self.max_len
            )));
        }
        Ok(ids)
    }

    /// The pi0.5 prompt's tokens exactly as the chosen reference builds them (see
    /// [`pi05_prompt_segments`]).
    pub fn encode_pi05(
        &self,
        task: &str,
        state_bins: Option<&[i32]>,
        format: PromptFormat,
    ) -> Result<Vec<u32>, PreprocessError> {
        if clean_task(task).trim().is_empty() {
            return Err(PreprocessError::new("prompt task is empty".to_string()));
        }
        self.encode_segments(&pi05_prompt_segments(task, state_bins, format))
    }

    /// Text of `ids`, special tokens skipped (for logs and tests).
    pub fn decode(&self, ids: &[u32]) -> Result<String, PreprocessError> {
        match &self.backend {
            Backend::Hf(t) => t
                .decode(ids, true)
                .map_err(|e| PreprocessError::new(format!("cannot decode tokens: {e}"))),
            Backend::SentencePiece(sp) => sp
                .decode(ids)
                .map_err(|e| PreprocessError::new(format!("cannot decode tokens: {e}"))),
        }
    }
}

/// The demo tokenizer's `<pad>` id, the same as PaliGemma's.
pub const DEMO_PAD_ID: u32 = 0;
/// The demo tokenizer's `<eos>` id, the same as PaliGemma's.
pub const DEMO_EOS_ID: u32 = 1;
/// The demo tokenizer's `<bos>` id, the same as PaliGemma's.
pub const DEMO_BOS_ID: u32 = 2;
/// The demo tokenizer's `<unk>` id, the same as PaliGemma's.
pub const DEMO_UNK_ID: u32 = 3;

/// Common words of robot tasks, given whole-word pieces so demo prompts stay short.
const DEMO_WORDS: &[&str] = &[
    "Task",
    "State",
    "Action",
    "the",
    "a",
    "an",
    "and",
    "to",
    "in",
    "on",
    "of",
    "into",
    "onto",
    "from",
    "with",
    "at",
    "up",
    "down",
    "left",
    "right",
    "top",
    "bottom",
    "front",
    "back",
    "pick",
    "place",
    "put",
    "move",
    "push",
    "pull",
    "open",
    "close",
    "turn",
    "grab",
    "lift",
    "drop",
    "stack",
    "pour",
    "wipe",
    "fold",
    "cup",
    "bowl",
    "plate",
    "box",
    "drawer",
    "door",
    "table",
    "block",
    "cube",
    "bottle",
    "mug",
    "lid",
    "towel",
    "shelf",
    "basket",
    "red",
    "green",
    "blue",
    "yellow",
    "black",
    "white",
    "it",
    "them",
    "object",
    "do",
    "something",
    "robot",
    "arm",
    "gripper",
    "stove",
    "microwave",
    "cabinet",
    "sink",
    "pot",
    "pan",
    "spoon",
    "fork",
    "knife",
];

fn demo_vocab() -> Vec<(String, f64)> {
    let mut vocab: Vec<(String, f64)> = vec![
        ("<pad>".into(), 0.0),
        ("<eos>".into(), 0.0),
        ("<bos>".into(), 0.0),
        ("<unk>".into(), 0.0),
    ];
    // SentencePiece byte-fallback pieces: any character outside the vocabulary becomes its
    // UTF-8 bytes, so every prompt encodes without <unk>. Scored far below real pieces.
    for b in 0..=255u8 {
        vocab.push((format!("<0x{b:02X}>"), -100.0));
    }
    // Scores are per piece, and the Unigram model maximises their sum, so a uniform -1 makes it
    // pick the segmentation with the fewest pieces: whole words and numbers where possible.
    let mut seen: std::collections::HashSet<String> =
        vocab.iter().map(|(p, _)| p.clone()).collect();
    let mut push = |piece: String, vocab: &mut Vec<(String, f64)>| {
        if seen.insert(piece.clone()) {
            vocab.push((piece, -1.0));
        }
    };
    push("\u{2581}".into(), &mut vocab);
    for c in (0x21u8..=0x7e).map(char::from) {
        push(c.to_string(), &mut vocab);
    }
    push("\n".into(), &mut vocab);
    // State bins (" 0" .. " 255" and a leading "-1"), the bulk of every pi0.5 prompt.
    for n in -1..=255i32 {
        push(format!("\u{2581}{n}"), &mut vocab);
    }
    for w in DEMO_WORDS {
        push(format!("\u{2581}{w}"), &mut vocab);
        push((*w).to_string(), &mut vocab);
    }
    vocab
}

/// A small deterministic SentencePiece-style tokenizer for the built-in demo model.
///
/// Layout like PaliGemma's: `<pad>` 0, `<eos>` 1, `<bos>` 2, `<unk>` 3, then the 256 byte
/// fallback pieces, printable ASCII, `\n`, `▁`-prefixed numbers -1..=255 and common task words;
/// under 1024 ids in all. Spaces become `▁` (a normaliser, as in Gemma's `tokenizer.json`), then
/// a Metaspace split without a prepended `▁` (Gemma's SentencePiece has no dummy prefix). Save
/// it with `tokenizer.save(path, false)` and load it with [`PromptTokenizer::from_file`].
pub fn build_demo_tokenizer() -> Tokenizer {
    let vocab = demo_vocab();
    let model = Unigram::from(vocab, Some(DEMO_UNK_ID as usize), true)
        .expect("demo vocabulary is non-empty and contains <unk>");
    let mut tokenizer = Tokenizer::new(model);
    tokenizer.with_normalizer(Some(
        Replace::new(" ", "\u{2581}").expect("literal pattern"),
    ));
    tokenizer.with_pre_tokenizer(Some(Metaspace::new('\u{2581}', PrependScheme::Never, true)));
    let decoders: Vec<DecoderWrapper> = vec![
        Replace::new("\u{2581}", " ")
            .expect("literal pattern")
            .into(),
        ByteFallback::new().into(),
        Fuse::new().into(),
    ];
    tokenizer.with_decoder(Some(DecoderSequence::new(decoders)));
    tokenizer.add_special_tokens(&[
        AddedToken::from("<pad>", true),
        AddedToken::from("<eos>", true),
        AddedToken::from("<bos>", true),
        AddedToken::from("<unk>", true),
    ]);
    tokenizer
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::preprocess::prompt::{
        discretize_state, pi05_prompt, pi05_prompt_segments, PromptFormat,
    };

    fn demo(max_len: usize) -> PromptTokenizer {
        PromptTokenizer::from_tokenizer(build_demo_tokenizer(), max_len).unwrap()
    }

    #[test]
    fn demo_layout_matches_paligemma_specials() {
        let t = build_demo_tokenizer();
        assert!(t.get_vocab_size(true) <= 1024, "{}", t.get_vocab_size(true));
        assert_eq!(t.token_to_id("<pad>"), Some(DEMO_PAD_ID));
        assert_eq!(t.token_to_id("<eos>"), Some(DEMO_EOS_ID));
        assert_eq!(t.token_to_id("<bos>"), Some(DEMO_BOS_ID));
        assert_eq!(t.token_to_id("<unk>"), Some(DEMO_UNK_ID));
    }

    /// The ids straight from the tokenizer, bypassing the cache.
    fn uncached(t: &PromptTokenizer, segments: &[&str]) -> Vec<u32> {
        let mut ids = vec![t.bos_id()];
        for s in segments {
            ids.extend(t.encode_uncached(s).unwrap());
        }
        ids
    }

    #[test]
    fn cached_segments_give_the_tokenizers_own_ids() {
        let t = demo(4096);
        let segments = ["pick up the red cup", "\n"];
        let first = t.encode_segments(&segments).unwrap();
        assert_eq!(first, uncached(&t, &segments));
        // Now from the cache, and with the segments in other combinations.
        assert_eq!(t.encode_segments(&segments).unwrap(), first);
        assert_eq!(
            t.encode_segments(&["\n", "pick up the red cup"]).unwrap(),
            uncached(&t, &["\n", "pick up the red cup"])
        );
        // Past the capacity the cache starts over; results stay the same and the map bounded.
        for i in 0..CACHED_SEGMENTS + 10 {
            let text = format!("move {i} blocks");
            assert_eq!(t.encode(&text).unwrap(), uncached(&t, &[&text]));
        }
        assert!(t.lock_cache().len() <= CACHED_SEGMENTS);
        assert_eq!(t.encode_segments(&segments).unwrap(), first);
        // A long segment is not kept.
        let long = "stack the cups ".repeat(CACHED_SEGMENT_BYTES / 10);
        assert_eq!(t.encode(&long).unwrap(), uncached(&t, &[&long]));
        assert!(!t.lock_cache().contains_key(&long));
    }

    #[test]
    fn demo_is_deterministic() {
        let a = build_demo_tokenizer().to_string(false).unwrap();
        let b = build_demo_tokenizer().to_string(false).unwrap();
        assert_eq!(a, b);
    }

    #[test]
    fn save_load_encode_decode_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("tokenizer.json");
        build_demo_tokenizer().save(&path, false).unwrap();
        let tok = PromptTokenizer::from_file(&path, 200).unwrap();
        let bins = discretize_state(&[-1.0, -0.5, 0.0, 0.25, 0.999, 2.0, -3.0, 0.1]);
        let prompt = pi05_prompt("pick_up the red cup", Some(&bins));
        let ids = tok.encode(&prompt).unwrap();
        assert_eq!(ids[0], DEMO_BOS_ID);
        assert_eq!(ids.iter().filter(|&&i| i == DEMO_BOS_ID).count(), 1);
        assert!(!ids.contains(&DEMO_EOS_ID) && !ids.contains(&DEMO_PAD_ID));
        assert!(!ids.contains(&DEMO_UNK_ID));
        assert!(ids.iter().all(|&i| (i as usize) < 1024));
        assert_eq!(tok.decode(&ids).unwrap(), prompt);
        // Whole-number pieces keep the state compact: one token per bin.
        let state_tokens = tok.encode(" 0 64 128 160 255 255 -1 140").unwrap().len() - 1;
        assert_eq!(state_tokens, 8);
    }

    #[test]
    fn any_ascii_and_unicode_survives() {
        let tok = demo(1000);
        let all_ascii: String = (0x20u8..=0x7e).map(char::from).collect();
        for text in [
            all_ascii.as_str(),
            "tab\there",
            "café ☕ 把杯子拿起来",
            "a\n\nb",
        ] {
            let ids = tok.encode(text).unwrap();
            assert!(!ids.contains(&DEMO_UNK_ID), "{text}");
            assert_eq!(tok.decode(&ids).unwrap(), text);
        }
    }

    #[test]
    fn segments_match_openpi_no_state_layout() {
        let tok = demo(200);
        let segs = pi05_prompt_segments("open_drawer", None, PromptFormat::Openpi);
        let ids = tok.encode_segments(&segs).unwrap();
        let task = tok.encode("open drawer").unwrap();
        let newline = tok.hf_tokenizer().unwrap().token_to_id("\n").unwrap();
        assert_eq!(ids[..task.len()], task[..]);
        assert_eq!(ids[task.len()..], [newline]);
    }

    #[test]
    fn encode_pi05_matches_segments_and_rejects_empty_task() {
        let tok = demo(200);
        let bins = [0, 17, 255];
        let a = tok
            .encode_pi05("wipe_table", Some(&bins), PromptFormat::Openpi)
            .unwrap();
        let b = tok.encode(&pi05_prompt("wipe_table", Some(&bins))).unwrap();
        assert_eq!(a, b);
        let e = tok
            .encode_pi05(" _ \n", Some(&bins), PromptFormat::Openpi)
            .unwrap_err();
        assert!(e.to_string().contains("task is empty"), "{e}");
    }

    #[test]
    fn bos_is_not_doubled_by_a_template() {
        // PaliGemma's tokenizer.json adds <bos> through its post-processor; we must not add two.
        let mut t = build_demo_tokenizer();
        let template = tokenizers::processors::template::TemplateProcessing::builder()
            .try_single("<bos> $A")
            .unwrap()
            .special_tokens(vec![("<bos>", DEMO_BOS_ID)])
            .build()
            .unwrap();
        t.with_post_processor(Some(template));
        let tok = PromptTokenizer::from_tokenizer(t, 50).unwrap();
        let ids = tok.encode("pick up").unwrap();
        assert_eq!(ids.iter().filter(|&&i| i == DEMO_BOS_ID).count(), 1);
    }

    #[test]
    fn errors_are_precise() {
        let tok = demo(5);
        assert!(tok.encode("").unwrap_err().to_string().contains("empty"));
        assert!(tok.encode("  ").is_err());
        let e = tok
            .encode("pick up the red cup and the blue bowl")
            .unwrap_err()
            .to_string();
        assert!(e.contains("maximum of 5"), "{e}");
        let n: usize = e.split_whitespace().nth(2).unwrap().parse().unwrap();
        assert!(n > 5, "{e}");
        assert!(tok.encode("pick up").is_ok());

        let dir = tempfile::tempdir().unwrap();
        let missing = dir.path().join("nope.json");
        let e = PromptTokenizer::from_file(&missing, 200)
            .unwrap_err()
            .to_string();
        assert!(e.contains("nope.json"), "{e}");
        let bad = dir.path().join("bad.json");
        std::fs::write(&bad, "{not json").unwrap();
        let e = PromptTokenizer::from_file(&bad, 200)
            .unwrap_err()
            .to_string();
        // A broken JSON file is reported as such, with the formats that are accepted.
        assert!(
            e.contains("bad.json") && e.contains("neither a tokenizer.json"),
            "{e}"
        );
        assert!(e.contains("paligemma_tokenizer.model"), "{e}");
        assert!(PromptTokenizer::from_tokenizer(build_demo_tokenizer(), 1).is_err());
    }
}
