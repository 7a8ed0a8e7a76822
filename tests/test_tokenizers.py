"""Action, byte and SentencePiece tokenizers and prompt building."""

from __future__ import annotations

import shutil

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from fisjax import tokenizers as tk

V = 515  # configs/tiny.py: 259 byte ids + 256 action bins


def openvla_ref(x, vocab=V, n=256, low=-1.0, high=1.0):
  """OpenVLA's binning re-derived by arithmetic: n edges, width (high - low) / (n - 1)."""
  x = np.clip(np.asarray(x, np.float64), low, high)
  width = (high - low) / (n - 1)
  d = np.minimum(np.floor((x - low) / width).astype(int) + 1, n)  # np.digitize: 1 .. n
  ids = vocab - d
  centres = low + (np.minimum(d, n - 1) - 0.5) * width
  return ids, centres


def test_action_encode_decode_vs_reference():
  tok = tk.ActionTokenizer(V)
  rng = np.random.default_rng(0)
  x = rng.uniform(-1.3, 1.3, (50, 4, 7))
  x[0, 0, :3] = [-1.0, 1.0, 0.0]
  ids = tok.encode(x)
  ref_ids, ref_centres = openvla_ref(x)
  assert ids.dtype == np.int32 and ids.shape == x.shape
  # Edges are exact multiples only up to rounding: skip values within 1e-9 of a bin edge.
  edge = np.abs(((np.clip(x, -1, 1) + 1) / (2 / 255) + 0.5) % 1 - 0.5) < 1e-9
  edge[0, 0, :3] = False  # -1, 0, 1 are placed exactly in both
  np.testing.assert_array_equal(ids[~edge], ref_ids[~edge])
  dec = tok.decode(ids)
  assert dec.dtype == np.float32
  np.testing.assert_allclose(dec[~edge], ref_centres[~edge], atol=1e-6)
  inside = np.abs(x) <= 1
  assert np.all(np.abs(dec - x)[inside] <= tok.bin_width / 2 + 1e-6)  # round trip
  assert ids[0, 0, 0] == V - 1 and ids[0, 0, 1] == V - 256  # low -> last id, high -> first


def test_action_ids_are_the_last_bins_and_decode_in_jit():
  tok = tk.ActionTokenizer(V)
  ids = tok.encode(np.linspace(-1, 1, 10001))
  assert set(ids.tolist()) == set(range(V - 256, V)) and tok.first_id == V - 256
  assert tok.is_action_token(np.array([V - 257, V - 256, V - 1])).tolist() == [False, True, True]
  got = jax.jit(tok.decode)(jnp.asarray(ids))
  assert isinstance(got, jax.Array) and got.dtype == jnp.float32
  np.testing.assert_array_equal(np.asarray(got), tok.decode(ids))
  assert bool(jax.jit(tok.is_action_token)(jnp.asarray(ids)).all())
  with pytest.raises(ValueError, match="actions.*non-finite"):
    tok.encode(np.array([0.0, np.nan]))


def test_vocab_overlap_is_an_error():
  with pytest.raises(ValueError, match=r"vocab_size.*515.*259.*256.*got 400"):
    tk.ActionTokenizer(400, text_tokenizer=tk.ByteTokenizer())
  tk.ActionTokenizer(515, text_tokenizer=tk.ByteTokenizer())
  config = ml_collections.ConfigDict(dict(
      text=dict(tokenizer="byte", sentencepiece_model=""), llm=dict(vocab_size=300),
      action_tokens=dict(n_bins=256, low=-1.0, high=1.0)))
  with pytest.raises(ValueError, match="llm.vocab_size"):
    tk.make_tokenizers(config)


def test_byte_tokenizer_round_trip():
  tok = tk.ByteTokenizer()
  text = "Pick up the café mug, 机器人 🤖!\n"
  ids = tok.encode(text, eos=True)
  assert ids[0] == 1 and ids[-1] == 2
  assert ids[1:-1] == [b + 3 for b in text.encode("utf-8")]
  assert max(ids) < tok.vocab_size == 259 and tok.pad_id == 0
  assert tok.decode(ids) == text
  assert tok.decode(ids + [300, 0, 0]) == text  # action ids and padding are skipped
  assert tok.encode("", bos=False) == []


def test_build_prompt_layout_and_masks():
  text, act = tk.ByteTokenizer(), tk.ActionTokenizer(V)
  actions = np.array([[0.5, -0.25, 1.0], [-1.0, 0.0, 0.1]], np.float32)
  out = tk.build_prompt(text, act, "open it", 40, "Do: {instruction}\n", plan="grasp",
                        actions=actions)
  prompt = [1] + [b + 3 for b in b"Do: open it\n"]
  plan = [b + 3 for b in b"grasp "]
  acts = openvla_ref(actions.reshape(-1))[0].tolist()
  seq = prompt + plan + acts + [2]
  assert out["tokens"].dtype == np.int32 and out["tokens"].shape == (40,)
  np.testing.assert_array_equal(out["tokens"], seq + [0] * (40 - len(seq)))
  np.testing.assert_array_equal(out["token_mask"], np.arange(40) < len(seq))
  np.testing.assert_array_equal(out["target_mask"],
                                (np.arange(40) >= len(prompt)) & (np.arange(40) < len(seq)))
  # Inference: prompt only, no eos, no targets.
  out = tk.build_prompt(text, act, "open it", 20, "Do: {instruction}\n")
  np.testing.assert_array_equal(out["tokens"][:len(prompt)], prompt)
  assert out["token_mask"].sum() == len(prompt) and not out["target_mask"].any()


def test_build_prompt_too_long():
  text, act = tk.ByteTokenizer(), tk.ActionTokenizer(V)
  # bos + 14 bytes of "close the box\n" + 7 action tokens + eos = 23.
  with pytest.raises(ValueError, match=r"'close the box'.*need 23 tokens.*max_len=16"):
    tk.build_prompt(text, act, "close the box", 16, actions=np.zeros((1, 7)))


def test_make_text_tokenizer_errors():
  missing = "/no/such/tokenizer.model"
  config = ml_collections.ConfigDict(dict(text=dict(tokenizer="sentencepiece",
                                                    sentencepiece_model=missing)))
  with pytest.raises(FileNotFoundError, match=r"sentencepiece_model.*/no/such/tokenizer.model"):
    tk.make_text_tokenizer(config)
  config.text.sentencepiece_model = ""
  with pytest.raises(FileNotFoundError, match="sentencepiece_model"):
    tk.make_text_tokenizer(config)
  config.text.tokenizer = "bytes"
  with pytest.raises(ValueError, match="'bytes'"):
    tk.make_text_tokenizer(config)
  config.text.tokenizer = "byte"
  assert isinstance(tk.make_text_tokenizer(config), tk.ByteTokenizer)


SENTENCES = [
    "close the box", "put the phone on the base", "water the plants", "close the fridge",
    "take the umbrella out of the stand", "slide the frame off the hanger",
    "put the wine bottle on the rack", "sweep the dirt to the dustpan", "close the laptop lid",
    "put the toilet seat down", "In: What action should the robot take to close the box?\nOut:",
    "grasp the lid 42",
]


@pytest.fixture(scope="module")
def sp_model(tmp_path_factory):
  sentencepiece = pytest.importorskip("sentencepiece")
  prefix = str(tmp_path_factory.mktemp("sp") / "tok")
  # LLaMA's special ids and normalisation (identity, whitespace kept, digits split).
  sentencepiece.SentencePieceTrainer.train(
      sentence_iterator=iter(SENTENCES * 5), model_prefix=prefix, vocab_size=96,
      model_type="bpe", unk_id=0, bos_id=1, eos_id=2, pad_id=-1, character_coverage=1.0,
      normalization_rule_name="identity", remove_extra_whitespaces=False, split_digits=True,
      minloglevel=2)
  return prefix + ".model"


def test_sentencepiece_matches_processor(sp_model):
  import sentencepiece

  sp = sentencepiece.SentencePieceProcessor(model_file=sp_model)
  config = ml_collections.ConfigDict(dict(text=dict(tokenizer="sentencepiece",
                                                    sentencepiece_model=sp_model)))
  tok = tk.make_text_tokenizer(config)
  assert (tok.vocab_size, tok.bos_id, tok.eos_id, tok.pad_id) == (96, 1, 2, 0)
  for s in SENTENCES + ["put the box  on the lid 24"]:
    assert tok.encode(s) == [1] + sp.encode(s)
    assert tok.encode(s, bos=False, eos=True) == sp.encode(s) + [2]
    assert tok.decode(tok.encode(s, eos=True)) == s
  # A prompt through build_prompt with the action ids on the last 16 ids of a 96-id vocabulary.
  act = tk.ActionTokenizer(96, n_bins=16, text_tokenizer=tok)
  out = tk.build_prompt(tok, act, "close the box", 48, "In: {instruction}?\nOut:",
                        actions=np.zeros((1, 2)))
  n = int(out["token_mask"].sum())
  prompt = [1] + sp.encode("In: close the box?\nOut:")
  np.testing.assert_array_equal(out["tokens"][:n], prompt + act.encode(np.zeros(2)).tolist() + [2])


def test_sentencepiece_matches_transformers_llama(sp_model, tmp_path):
  transformers = pytest.importorskip("transformers")
  # transformers 5 ignores LlamaTokenizer(vocab_file=...) (an empty vocabulary); from_pretrained
  # converts a directory's tokenizer.model, and needs LLaMA-2's add_bos_token spelled out.
  shutil.copy(sp_model, tmp_path / "tokenizer.model")
  ref = transformers.LlamaTokenizer.from_pretrained(str(tmp_path), legacy=True,
                                                    add_bos_token=True)
  tok = tk.SentencePieceTokenizer(sp_model)
  for s in SENTENCES:
    assert tok.encode(s) == ref(s)["input_ids"]
    assert tok.decode(tok.encode(s)) == ref.decode(ref(s)["input_ids"], skip_special_tokens=True)
