"""Make the SentencePiece reference fixtures of `tests/sentencepiece.rs`.

Trains small SentencePiece models with the `sentencepiece` package itself and records the ids
that package gives for a few thousand strings, so the Rust reader in
`src/preprocess/sentencepiece.rs` is checked against the reference implementation, not against
our reading of it.

Models (all with `byte_fallback=True` and PaliGemma's special-piece layout: `<pad>` 0,
`<eos>` 1, `<bos>` 2, `<unk>` 3):
- `bpe.model`: PaliGemma/Gemma style, the kind openpi's `paligemma_tokenizer.model` is. BPE,
  `identity` normaliser, no dummy prefix, whitespace kept as is, digits split, whitespace-only
  pieces allowed, user-defined symbols (`<loc0000>`, `<start_of_turn>`, `\\n`, ...).
- `unigram.model`: the same settings with the Unigram (Viterbi) model.
- `unigram_rules.model`: SentencePiece's default whitespace handling (dummy prefix, extra
  whitespace removed) with a small custom normalisation rule table, so the precompiled
  charsmap path of the normaliser is covered without NFKC's 240 kB table.
- `bpe_suffix.model`: BPE with `treat_whitespace_as_suffix=True` and a dummy prefix (which then
  goes at the end).
- `bpe_unused.model`: `bpe.model` with a third of its pieces marked UNUSED.

Output: `tests/fixtures/sentencepiece/{name}.model` and `expected.json`:
`{"sentencepiece_version", "strings": [...], "models": {name: {"stride": k, "ids": [[...], ...],
"decoded": {j: text}}}}`, where `ids[j]` is `encode(strings[j * k], add_bos=True)` as openpi
calls it and `decoded` holds `decode(ids[j])` only where it differs from that string.

Usage: `pip install sentencepiece==0.2.0 protobuf && python scripts/gen_sentencepiece_fixtures.py`
(`--out DIR` to write elsewhere). Deterministic: the same package version writes the same files.

Why 0.2.0: it is the version openpi locks (its `uv.lock`), so the ids pi0.5 policies were trained
with. Later releases changed Unigram's scoring of user-defined pieces and its score arithmetic
(0.2.3 gives other ids for 37 of the `unigram` strings here); BPE, PaliGemma's model type, gives
the same ids for every string in both.
"""

from __future__ import annotations

import argparse
import json
import random
import tempfile
from pathlib import Path
from typing import Any

import sentencepiece as spm
from sentencepiece import sentencepiece_model_pb2 as _model_pb2  # needs the `protobuf` package

# The generated message classes are made at import time, so type checkers see no attributes.
model_pb2: Any = _model_pb2

# The sentencepiece release the reference ids come from (see the module docstring).
REFERENCE_VERSION = "0.2.0"
SEED = 20240607
# Extra models are checked on every STRIDE-th string (see `main`).
STRIDE = 5

# Task vocabulary of robot prompts (the text pi0.5 actually sees), with some other languages.
TASK_WORDS = (
    "pick up put place the a an red blue green yellow black white cube block cup mug bowl "
    "plate bottle lid towel drawer door cabinet shelf basket table stove sink microwave pot "
    "pan spoon fork knife marker pen sponge into onto in on of from to with and then left right "
    "top bottom front back open close turn push pull wipe fold stack pour lift drop grab move "
    "slowly carefully gripper robot arm object something"
).split()
OTHER_WORDS = (
    "café naïve über Ärger déjà vu señor coöperate façade jalapeño smörgåsbord "
    "把 杯子 拿起来 放在 桌子 上 打开 抽屉 请 机器人 "
    "コップ を 持ち上げて ください 箱 の 中 "
    "컵을 들어 올리세요 "
    "поднимите красный кубик "
    "ضع الكوب على الطاولة "
    "कप उठाओ "
    "☕ 🍎 🤖 👍"
).split()
SPECIAL_LIKE = [
    "<bos>",
    "<eos>",
    "<pad>",
    "<unk>",
    "<mask>",
    "<0x41>",
    "<0xZZ>",
    "<loc0000>",
    "<loc0001>",
    "<loc1023>",
    "<loc00",
    "<loc10234>",
    "<seg000>",
    "<seg127>",
    "<start_of_turn>",
    "<end_of_turn>",
    "<start_of_turn",
    "<unused0>",
]
# User-defined symbols as Gemma/PaliGemma have them (location and segmentation tokens, turn
# markers, newline and whitespace runs), a handful of each kind. The 4-space run is written with
# U+2581 because the model matches user-defined symbols in the normalised text too.
USER_DEFINED = [
    "<start_of_turn>",
    "<end_of_turn>",
    "<loc0000>",
    "<loc0001>",
    "<loc1023>",
    "<seg000>",
    "<seg127>",
    "<unused0>",
    "\n",
    "\n\n",
    "\u2581\u2581\u2581\u2581",
]
CONTROL = ["<mask>"]

# Characters random strings are drawn from: every class the normaliser and the models treat
# differently (ASCII, whitespace kinds, combining marks, CJK, emoji with ZWJ and variation
# selectors, astral and private-use code points, U+2581 itself, U+FFFD, NUL).
CHAR_POOL = (
    list("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789")
    + list(" \t\n\r\u00a0\u3000\u2003\u200b\u2581")
    + list(".,;:!?'\"()[]{}<>/\\|@#$%^&*-_=+~`")
    + list("éèêëàâäçñöüßøåÉÀÇ\u0301\u0308ﬁﬂ")
    + list("的一是不了人我在有他这中大来上国个到说们为子和你地出道也时年把杯桌")
    + list("ぁあいうえおカタナ한국어кирилцаعربيहिन्दी")
    + ["😀", "🍎", "🤖", "👍🏽", "👩\u200d💻", "❤\ufe0f", "🇫🇷", "\U0001f9ea", "\U0010fffd"]
    + ["\ue000", "\ufffd", "\x00", "\x7f", "Ａ", "ｂ", "１", "①"]
)


def corpus(rng: random.Random) -> list[str]:
    """Training sentences: pi0.5 prompts, plain tasks, some multilingual text, and runs of one
    character (so the models learn pieces like `▁▁` or `..` that can be formed at overlapping
    places, where the order of BPE's merges decides the result)."""
    lines: list[str] = []
    for _ in range(400):
        run = rng.choice([" ", ".", "!", "-", "=", "z", "o"]) * rng.randint(2, 9)
        lines.append(rng.choice(TASK_WORDS) + run + rng.choice(TASK_WORDS))
    for _ in range(4000):
        task = " ".join(rng.choice(TASK_WORDS) for _ in range(rng.randint(2, 9)))
        bins = " ".join(str(rng.randint(0, 255)) for _ in range(rng.choice([7, 8, 14, 32])))
        kind = rng.random()
        if kind < 0.4:
            lines.append(f"Task: {task}, State: {bins};")
            lines.append("Action: ")
        elif kind < 0.7:
            lines.append(task.capitalize() + rng.choice([".", "!", "", "?"]))
        else:
            words = [rng.choice(OTHER_WORDS + TASK_WORDS) for _ in range(rng.randint(2, 8))]
            lines.append(" ".join(words))
    return lines


def random_text(rng: random.Random, max_len: int) -> str:
    return "".join(rng.choice(CHAR_POOL) for _ in range(rng.randint(1, max_len)))


def test_strings(rng: random.Random) -> list[str]:
    """Inputs whose reference ids are recorded: fixed edge cases, then random ones."""
    fixed = [
        "",
        " ",
        "  ",
        "\n",
        "\t",
        "\n\n\n",
        "a",
        " a",
        "a ",
        "  a  b   c    d     e  ",
        "\u2581",
        "\u2581a \u2581 b",
        "Task: pick up the cube, State: 12 255 0 128;\nAction: ",
        "Task: pick up the cube, State: -1 0 255;\nAction: ",
        "Task: open drawer;\nAction: ",
        "pick up the red cup",
        "PICK UP THE RED CUP",
        "café ☕ 把杯子拿起来",
        "👩\u200d💻👍🏽🇫🇷",
        "e\u0301 vs \u00e9",
        "ﬁve ﬂags",
        "Ａｂｃ １２３ ①",
        "tab\there\tand\t\tthere",
        "line1\r\nline2\rline3",
        "a\u3000b\u00a0c",
        "<bos>pick<eos>",
        "<loc0000><loc0001><loc1023> <seg000><seg127>",
        "<start_of_turn>user\npick up the cup<end_of_turn>\n",
        "<loc10234> <loc00 <0x41> <unk> <pad> <mask>",
        "    four spaces     five\n\n\nthree newlines",
        "0123456789 00 000 255255",
        "\x00nul\x7f",
        "\U0010fffd\ue000\ufffd",
        "a" * 300,
        "ab" * 150,
        "zzz zzzz zzzzz ... .... ..... !!! ---- ===== ooo",
        "wipe" + " " * 7 + "table" + "." * 7,
        " ".join(["pick up the cube"] * 20),
    ]
    out = list(fixed)
    for _ in range(600):
        task = " ".join(rng.choice(TASK_WORDS) for _ in range(rng.randint(1, 10)))
        bins = " ".join(
            str(rng.choice([-1, 0, 255, 128]) if rng.random() < 0.1 else rng.randint(0, 255))
            for _ in range(rng.choice([7, 8, 8, 8, 14, 32]))
        )
        out.append(f"Task: {task}, State: {bins};\nAction: ")
    for _ in range(300):
        out.append(" ".join(rng.choice(TASK_WORDS) for _ in range(rng.randint(1, 10))))
        out.append("\n")
    for _ in range(300):
        words = [
            rng.choice(OTHER_WORDS + TASK_WORDS + SPECIAL_LIKE) for _ in range(rng.randint(1, 8))
        ]
        sep = rng.choice([" ", "  ", "", "\t", "\n", " \n ", "\u3000"])
        out.append(sep.join(words))
    for _ in range(1300):
        out.append(random_text(rng, 16))
    for _ in range(150):
        ws = rng.choice([" ", "\t", "\n", "\u3000", "\u00a0", "\u2581"])
        lead, trail = ws * rng.randint(0, 5), ws * rng.randint(0, 5)
        out.append(lead + random_text(rng, 12) + trail)
    for _ in range(10):
        out.append(random_text(rng, 200))
    return out


# Custom normalisation rules for `unigram_rules.model` (source code points -> target), in the
# TSV form `normalization_rule_tsv` takes: single and multi-code-point sources, a rule to the
# empty string, and rules that produce spaces (so the whitespace collapsing sees rule output).
RULES = [
    ("FB01", "66 69"),  # ﬁ -> fi
    ("FB02", "66 6C"),  # ﬂ -> fl
    ("65 301", "E9"),  # e + combining acute -> é (longest match over the single e)
    ("FF21", "41"),  # Ａ -> A
    ("FF42", "62"),  # ｂ -> b
    ("FF11", "31"),  # １ -> 1
    ("2460", "31"),  # ① -> 1
    ("3000", "20"),  # ideographic space -> space
    ("A0", "20"),  # no-break space -> space
    ("9", "20"),  # tab -> space
    ("200B", ""),  # zero-width space -> nothing
    ("2003", "20 20"),  # em space -> two spaces
]


def train(name: str, workdir: Path, **options: Any) -> bytes:
    prefix = workdir / name
    common: dict[str, Any] = dict(
        input=str(workdir / "corpus.txt"),
        model_prefix=str(prefix),
        byte_fallback=True,
        character_coverage=0.9995,  # some corpus characters stay out: byte fallback in use
        pad_id=0,
        eos_id=1,
        bos_id=2,
        unk_id=3,
        pad_piece="<pad>",
        eos_piece="<eos>",
        bos_piece="<bos>",
        unk_piece="<unk>",
        user_defined_symbols=USER_DEFINED,
        control_symbols=CONTROL,
        num_threads=1,
        shuffle_input_sentence=False,
        minloglevel=2,
    )
    common.update(options)
    spm.SentencePieceTrainer.train(**common)
    # The trainer records the corpus, rule and output paths (a temporary folder): drop them so the file
    # is the same on every run and names nothing of this machine.
    model = model_pb2.ModelProto()
    model.ParseFromString((workdir / f"{name}.model").read_bytes())
    del model.trainer_spec.input[:]
    model.trainer_spec.ClearField("model_prefix")
    model.normalizer_spec.ClearField("normalization_rule_tsv")  # compiled into the charsmap
    return bytes(model.SerializeToString())


def with_unused_pieces(proto: bytes, rng: random.Random) -> bytes:
    """The model with a third of its multi-character NORMAL pieces marked UNUSED.

    What `SetVocabulary` does in C++ (which the Python package does not expose): BPE still
    merges through unused pieces and splits them back into their parts afterwards; Unigram skips
    them.
    """
    model = model_pb2.ModelProto()
    model.ParseFromString(proto)
    normal = model_pb2.ModelProto.SentencePiece.NORMAL
    for piece in model.pieces:
        if piece.type == normal and len(piece.piece) > 1 and rng.random() < 1 / 3:
            piece.type = model_pb2.ModelProto.SentencePiece.UNUSED
    return bytes(model.SerializeToString())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    root = Path(__file__).resolve().parent.parent
    ap.add_argument("--out", type=Path, default=root / "tests/fixtures/sentencepiece")
    ap.add_argument(
        "--any-version",
        action="store_true",
        help=f"allow a sentencepiece other than {REFERENCE_VERSION} (the ids may then differ)",
    )
    args = ap.parse_args()
    if spm.__version__ != REFERENCE_VERSION and not args.any_version:
        raise SystemExit(
            f"sentencepiece {spm.__version__} is installed; the fixtures are made with "
            f"{REFERENCE_VERSION} (pip install sentencepiece=={REFERENCE_VERSION}), or pass "
            "--any-version"
        )
    spm.set_random_generator_seed(SEED)
    rng = random.Random(SEED)
    lines = corpus(rng)
    strings = test_strings(rng)

    # PaliGemma's (Gemma's) normaliser and splitting settings, as its tokenizer.model has them.
    paligemma = dict(
        normalization_rule_name="identity",
        add_dummy_prefix=False,
        remove_extra_whitespaces=False,
        split_digits=True,
        allow_whitespace_only_pieces=True,
    )
    models: dict[str, bytes] = {}
    with tempfile.TemporaryDirectory() as tmp:
        workdir = Path(tmp)
        (workdir / "corpus.txt").write_text("\n".join(lines) + "\n", encoding="utf-8")
        (workdir / "rules.tsv").write_text(
            "".join(f"{src}\t{dst}\t# rule\n" for src, dst in RULES), encoding="utf-8"
        )
        models["bpe"] = train("bpe", workdir, model_type="bpe", vocab_size=800, **paligemma)
        models["unigram"] = train(
            "unigram", workdir, model_type="unigram", vocab_size=700, **paligemma
        )
        models["unigram_rules"] = train(
            "unigram_rules",
            workdir,
            model_type="unigram",
            vocab_size=600,
            normalization_rule_tsv=str(workdir / "rules.tsv"),
        )
        models["bpe_suffix"] = train(
            "bpe_suffix",
            workdir,
            model_type="bpe",
            vocab_size=600,
            normalization_rule_name="identity",
            treat_whitespace_as_suffix=True,
        )
    models["bpe_unused"] = with_unused_pieces(models["bpe"], rng)

    args.out.mkdir(parents=True, exist_ok=True)
    expected: dict[str, Any] = {
        "sentencepiece_version": spm.__version__,
        "strings": strings,
        "models": {},
    }
    for name, proto in models.items():
        (args.out / f"{name}.model").write_bytes(proto)
        sp = spm.SentencePieceProcessor(model_proto=proto)
        # The two PaliGemma-style models see every string; the others every STRIDE-th one, which
        # keeps expected.json under a megabyte and still covers every kind of input.
        stride = 1 if name in ("bpe", "unigram") else STRIDE
        ids = [sp.encode(s, add_bos=True) for s in strings[::stride]]
        decoded = {}
        for j, row in enumerate(ids):
            text = sp.decode(row)
            if text != strings[j * stride]:
                decoded[str(j)] = text
        expected["models"][name] = {"stride": stride, "ids": ids, "decoded": decoded}
        print(f"{name}: {sp.get_piece_size()} pieces, {len(proto)} bytes, {len(ids)} strings")
    text = json.dumps(expected, ensure_ascii=False, separators=(",", ":"))
    (args.out / "expected.json").write_text(text + "\n", encoding="utf-8")
    print(f"{len(strings)} strings, expected.json {len(text.encode())} bytes")


if __name__ == "__main__":
    main()
