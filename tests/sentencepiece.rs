//! The SentencePiece reader against the `sentencepiece` library itself: for every fixture model
//! (tests/fixtures/sentencepiece, made by scripts/gen_sentencepiece_fixtures.py) our ids must be
//! exactly the library's `encode(text, add_bos=True)` and our decoding its `decode`, string by
//! string. Also: `PromptTokenizer::from_file` takes a `.model` (and still a `tokenizer.json`), and
//! a broken `.model` gives an error naming the file and the accepted formats.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use imle_vla::preprocess::sentencepiece::{Algorithm, SentencePiece};
use imle_vla::preprocess::{build_demo_tokenizer, PromptTokenizer};
use serde::Deserialize;

#[derive(Deserialize)]
struct Expected {
    sentencepiece_version: String,
    strings: Vec<String>,
    models: HashMap<String, ModelExpected>,
}

#[derive(Deserialize)]
struct ModelExpected {
    /// `ids[j]` belongs to `strings[j * stride]`.
    stride: usize,
    ids: Vec<Vec<u32>>,
    /// `decode(ids[j])` where it differs from the string.
    decoded: HashMap<String, String>,
}

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/sentencepiece")
}

fn expected() -> Expected {
    let text = std::fs::read_to_string(fixtures().join("expected.json")).unwrap();
    serde_json::from_str(&text).unwrap()
}

fn pieces(sp: &SentencePiece, ids: &[u32]) -> Vec<String> {
    ids.iter()
        .map(|&i| sp.id_to_piece(i).unwrap_or("<out of range>").to_string())
        .collect()
}

/// Encode and decode every string of the model's share and require the reference's results;
/// the first difference fails the test with both segmentations. Returns the strings checked.
fn check_model(name: &str, algorithm: Algorithm) -> usize {
    let all = expected();
    let reference = &all.models[name];
    let sp = SentencePiece::from_file(&fixtures().join(format!("{name}.model"))).unwrap();
    assert_eq!(sp.algorithm(), algorithm);
    let bos = sp.bos_id().expect("fixtures have <bos>");
    assert_eq!(bos, 2);
    assert_eq!(
        reference.ids.len(),
        all.strings.len().div_ceil(reference.stride),
        "{name}: expected.json covers every {}th string",
        reference.stride
    );
    for (j, want) in reference.ids.iter().enumerate() {
        let text = &all.strings[j * reference.stride];
        let mut ours = vec![bos];
        ours.extend(sp.encode(text).unwrap());
        assert!(
            ours == *want,
            "{name}: first mismatch at string {} {text:?} (sentencepiece {})\n  sentencepiece: \
             {want:?}\n  {:?}\n  ours:          {ours:?}\n  {:?}",
            j * reference.stride,
            all.sentencepiece_version,
            pieces(&sp, want),
            pieces(&sp, &ours),
        );
        let want_text = reference.decoded.get(&j.to_string()).unwrap_or(text);
        assert_eq!(
            &sp.decode(want).unwrap(),
            want_text,
            "{name}: decode of string {}",
            j * reference.stride
        );
    }
    eprintln!(
        "{name}: {} of {} strings give sentencepiece {}'s ids and text",
        reference.ids.len(),
        reference.ids.len(),
        all.sentencepiece_version
    );
    reference.ids.len()
}

#[test]
fn bpe_paligemma_style_matches_sentencepiece() {
    assert_eq!(check_model("bpe", Algorithm::Bpe), 2998);
}

#[test]
fn unigram_paligemma_style_matches_sentencepiece() {
    assert_eq!(check_model("unigram", Algorithm::Unigram), 2998);
}

#[test]
fn unigram_with_charsmap_dummy_prefix_and_whitespace_removal_matches_sentencepiece() {
    let sp = SentencePiece::from_file(&fixtures().join("unigram_rules.model")).unwrap();
    assert_eq!(sp.normalizer_name(), "user_defined");
    assert!(check_model("unigram_rules", Algorithm::Unigram) >= 500);
}

#[test]
fn bpe_with_whitespace_suffix_matches_sentencepiece() {
    assert!(check_model("bpe_suffix", Algorithm::Bpe) >= 500);
}

#[test]
fn bpe_with_unused_pieces_matches_sentencepiece() {
    // The unused pieces must make a difference, or this test would only repeat the BPE one.
    let all = expected();
    let (plain, unused) = (&all.models["bpe"], &all.models["bpe_unused"]);
    let differ = unused
        .ids
        .iter()
        .enumerate()
        .filter(|(j, ids)| plain.ids[j * unused.stride] != **ids)
        .count();
    assert!(differ > 50, "only {differ} strings differ");
    assert!(check_model("bpe_unused", Algorithm::Bpe) >= 500);
}

#[test]
fn fixture_models_have_paligemma_layout() {
    for name in ["bpe", "unigram"] {
        let sp = SentencePiece::from_file(&fixtures().join(format!("{name}.model"))).unwrap();
        assert_eq!(sp.normalizer_name(), "identity");
        assert_eq!(
            (sp.pad_id(), sp.eos_id(), sp.bos_id(), sp.unk_id()),
            (Some(0), Some(1), Some(2), 3)
        );
        assert_eq!(sp.id_to_piece(2), Some("<bos>"));
        // PaliGemma-style user-defined pieces come out whole.
        let ids = sp.encode("<loc0001><seg127>").unwrap();
        assert_eq!(pieces(&sp, &ids), ["<loc0001>", "<seg127>"]);
    }
}

/// The ids `PromptTokenizer` gives must be the reference's too (BOS once, cache in between).
#[test]
fn prompt_tokenizer_loads_a_model_file_and_gives_the_reference_ids() {
    let all = expected();
    let reference = &all.models["bpe"];
    let tok = PromptTokenizer::from_file(&fixtures().join("bpe.model"), 4096).unwrap();
    assert_eq!(tok.bos_id(), 2);
    assert_eq!(tok.vocab_size(), 800);
    assert!(tok.sentencepiece().is_some() && tok.hf_tokenizer().is_none());
    let mut prompts = 0;
    for (text, want) in all.strings.iter().zip(&reference.ids) {
        if text.trim().is_empty() {
            continue; // the prompt tokenizer refuses empty prompts
        }
        // Twice: the second answer comes from the segment cache.
        assert_eq!(&tok.encode(text).unwrap(), want, "{text:?}");
        assert_eq!(&tok.encode(text).unwrap(), want, "{text:?}");
        prompts += text.starts_with("Task: ") as usize;
    }
    assert!(prompts >= 600, "{prompts} pi0.5 prompts");
    // openpi's no-state layout: encode(task, add_bos=True) + encode("\n").
    let task = tok.encode("pick up the cube").unwrap();
    let newline = tok.sentencepiece().unwrap().encode("\n").unwrap();
    let ids = tok
        .encode_pi05(
            "pick_up the cube",
            None,
            imle_vla::preprocess::PromptFormat::Openpi,
        )
        .unwrap();
    assert_eq!(ids, [task, newline].concat());
    assert_eq!(
        tok.decode(&ids).unwrap(),
        "pick up the cube\n",
        "decode drops <bos>"
    );
}

#[test]
fn model_file_under_another_name_and_tokenizer_json_still_load() {
    let dir = tempfile::tempdir().unwrap();
    // A ModelProto that is not named *.model is recognised by its content.
    let renamed = dir.path().join("tokenizer.bin");
    std::fs::copy(fixtures().join("unigram.model"), &renamed).unwrap();
    let tok = PromptTokenizer::from_file(&renamed, 200).unwrap();
    assert!(tok.sentencepiece().is_some());
    let direct = SentencePiece::from_file(&fixtures().join("unigram.model")).unwrap();
    let mut want = vec![2];
    want.extend(direct.encode("pick up the red cup").unwrap());
    assert_eq!(tok.encode("pick up the red cup").unwrap(), want);

    // tokenizer.json keeps working, whatever its name.
    for name in ["tokenizer.json", "tok"] {
        let json = dir.path().join(name);
        build_demo_tokenizer().save(&json, false).unwrap();
        let tok = PromptTokenizer::from_file(&json, 200).unwrap();
        assert!(tok.hf_tokenizer().is_some(), "{name}");
        assert_eq!(tok.bos_id(), 2);
        assert_eq!(
            tok.decode(&tok.encode("pick up").unwrap()).unwrap(),
            "pick up"
        );
    }
}

#[test]
fn broken_model_files_name_the_file_and_the_formats() {
    let dir = tempfile::tempdir().unwrap();
    let good = std::fs::read(fixtures().join("bpe.model")).unwrap();
    let cases: [(&str, &[u8]); 3] = [
        ("truncated.model", &good[..good.len() / 2]),
        ("garbage.model", b"\xff\xff\xff\xff not a proto"),
        ("paligemma_tokenizer.model", b"{\"version\": \"1.0\"}"),
    ];
    for (name, bytes) in cases {
        let path = dir.path().join(name);
        std::fs::write(&path, bytes).unwrap();
        let e = PromptTokenizer::from_file(&path, 200)
            .unwrap_err()
            .to_string();
        assert!(e.contains(&path.display().to_string()), "{e}");
        assert!(
            e.contains("tokenizer.json") && e.contains("paligemma_tokenizer.model"),
            "{e}"
        );
    }
    // Neither format: the message says both were tried.
    let path = dir.path().join("tokenizer.txt");
    std::fs::write(&path, b"hello").unwrap();
    let e = PromptTokenizer::from_file(&path, 200)
        .unwrap_err()
        .to_string();
    assert!(e.contains("tokenizer.txt") && e.contains("neither"), "{e}");
    // A missing .model file.
    let e = PromptTokenizer::from_file(&dir.path().join("nope.model"), 200)
        .unwrap_err()
        .to_string();
    assert!(e.contains("nope.model"), "{e}");
}

/// A model with PaliGemma's layout and size as public sources give it (the real file cannot be
/// fetched here): 257,152 pieces, `<pad>`/`<eos>`/`<bos>`/`<unk>` at 0..=3, BPE with byte
/// fallback, the `identity` normaliser without dummy prefix or whitespace removal, and the 1,024
/// `<locNNNN>` and 128 `<segNNN>` pieces from id 256,000 on (their type, user-defined, is our
/// assumption). It must load through `PromptTokenizer::from_file` in reasonable time, fit the
/// model's vocabulary (257,152) and keep those pieces whole.
#[test]
fn paligemma_sized_model_loads_and_keeps_location_tokens_whole() {
    use imle_vla::preprocess::sentencepiece::proto::{
        ModelProto, ModelType, NormalizerSpec, PieceType, SentencePiece as Piece, TrainerSpec,
    };
    use prost::Message;

    let piece = |text: String, score: f32, kind: PieceType| Piece {
        piece: Some(text),
        score: Some(score),
        r#type: Some(kind as i32),
    };
    let mut pieces = vec![
        piece("<pad>".into(), 0.0, PieceType::Control),
        piece("<eos>".into(), 0.0, PieceType::Control),
        piece("<bos>".into(), 0.0, PieceType::Control),
        piece("<unk>".into(), 0.0, PieceType::Unknown),
    ];
    pieces.extend((0..=255u8).map(|b| piece(format!("<0x{b:02X}>"), 0.0, PieceType::Byte)));
    // Characters and the chain of merges that makes "▁pick" (BPE only joins pairs whose result is
    // a piece), then filler up to the location tokens; "▁pick" is the last piece before them.
    for c in ['\u{2581}', 'p', 'i', 'c', 'k'] {
        pieces.push(piece(c.to_string(), -1e6, PieceType::Normal));
    }
    for (i, p) in ["\u{2581}p", "\u{2581}pi", "\u{2581}pic"]
        .into_iter()
        .enumerate()
    {
        pieces.push(piece(p.to_string(), -1.0 - i as f32, PieceType::Normal));
    }
    let mut filler = 0;
    while pieces.len() < 255_999 {
        let score = -10.0 - filler as f32;
        pieces.push(piece(
            format!("\u{2581}w{filler}"),
            score,
            PieceType::Normal,
        ));
        filler += 1;
    }
    pieces.push(piece("\u{2581}pick".into(), -4.0, PieceType::Normal));
    pieces.extend((0..1024).map(|i| piece(format!("<loc{i:04}>"), 0.0, PieceType::UserDefined)));
    pieces.extend((0..128).map(|i| piece(format!("<seg{i:03}>"), 0.0, PieceType::UserDefined)));
    assert_eq!(pieces.len(), 257_152);
    let model = ModelProto {
        pieces,
        trainer_spec: Some(TrainerSpec {
            model_type: Some(ModelType::Bpe as i32),
            vocab_size: Some(257_152),
            byte_fallback: Some(true),
            split_digits: Some(true),
            allow_whitespace_only_pieces: Some(true),
            pad_id: Some(0),
            eos_id: Some(1),
            bos_id: Some(2),
            unk_id: Some(3),
            pad_piece: Some("<pad>".into()),
            eos_piece: Some("<eos>".into()),
            bos_piece: Some("<bos>".into()),
            unk_piece: Some("<unk>".into()),
            ..Default::default()
        }),
        normalizer_spec: Some(NormalizerSpec {
            name: Some("identity".into()),
            precompiled_charsmap: Some(Vec::new()),
            add_dummy_prefix: Some(false),
            remove_extra_whitespaces: Some(false),
            escape_whitespaces: Some(true),
        }),
        denormalizer_spec: None,
    };
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("paligemma_tokenizer.model");
    std::fs::write(&path, model.encode_to_vec()).unwrap();

    let started = std::time::Instant::now();
    let tok = PromptTokenizer::from_file(&path, 200).unwrap();
    eprintln!("257,152-piece model loaded in {:?}", started.elapsed());
    assert_eq!(tok.vocab_size(), 257_152);
    assert_eq!(tok.bos_id(), 2);
    let ids = tok.encode("<loc0256><seg012> pick").unwrap();
    assert_eq!(ids, [2, 256_256, 257_036, 255_999]);
    assert_eq!(tok.decode(&ids).unwrap(), "<loc0256><seg012> pick");
}
