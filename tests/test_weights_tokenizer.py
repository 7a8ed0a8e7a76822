"""The LLaMA SentencePiece tokenizer from a checkpoint directory, against transformers, and
OpenVLA's bare "▁" piece before the action tokens.

The test trains a small BPE model with LLaMA-2's settings (identity normalisation, whitespace
kept, a dummy prefix, byte fallback, split digits, unk/bos/eos = 0/1/2) and saves it as
``tokenizer.model`` in a directory, as checkpoints hold it.
"""

from __future__ import annotations

import random

import ml_collections
import numpy as np
import pytest

from fisjax import tokenizers as tk

sentencepiece = pytest.importorskip("sentencepiece")

WORDS = ("the robot pick up cup place it on table open close drawer box laptop lid toilet seat "
         "down sweep to dustpan fridge phone base take umbrella out of stand frame off hanger "
         "wine at rack water plants what action should in").split()
TEMPLATE = "In: What action should the robot take to {instruction}?\nOut: "  # configs/fis7b.py
TEXTS = ["close the box", "put the phone on the base", "grasp the lid 42", "ü ñ 中文 ünïcode",
         "tabs\tand\nnewlines", "two  spaces", "trailing ", TEMPLATE.format(instruction="open it")]


@pytest.fixture(scope="module")
def llama_like_dir(tmp_path_factory):
  rng = random.Random(0)
  lines = [" ".join(rng.choice(WORDS) for _ in range(rng.randint(3, 10))) for _ in range(2000)]
  lines += [TEMPLATE.format(instruction=" ".join(rng.choice(WORDS) for _ in range(4)))
            for _ in range(300)]
  path = tmp_path_factory.mktemp("llama_tok")
  sentencepiece.SentencePieceTrainer.train(
      sentence_iterator=iter(lines), model_prefix=str(path / "tokenizer"), vocab_size=400,
      model_type="bpe", normalization_rule_name="identity", remove_extra_whitespaces=False,
      add_dummy_prefix=True, byte_fallback=True, split_digits=True,
      allow_whitespace_only_pieces=True,
      unk_id=0, bos_id=1, eos_id=2, pad_id=-1, character_coverage=1.0, minloglevel=2)
  return path


def test_from_checkpoint_dir_matches_transformers(llama_like_dir):
  """Same ids as ``transformers.LlamaTokenizer`` built from the same ``tokenizer.model``.

  (transformers 5 converts the model to its ``tokenizers`` backend; ``legacy=True`` and
  ``add_bos_token=True`` are LLaMA-2's settings. Text that STARTS with a space is left out: there
  transformers 5's Metaspace adds no dummy prefix while SentencePiece, and so LLaMA's own
  tokenizer, does; prompts never start with one.)
  """
  transformers = pytest.importorskip("transformers")
  ref = transformers.LlamaTokenizer.from_pretrained(str(llama_like_dir), legacy=True,
                                                    add_bos_token=True)
  config = ml_collections.ConfigDict(dict(text=dict(tokenizer="sentencepiece",
                                                    sentencepiece_model=str(llama_like_dir))))
  tok = tk.make_text_tokenizer(config)  # a directory: finds tokenizer.model
  assert (tok.vocab_size, tok.bos_id, tok.eos_id) == (len(ref), 1, 2)
  for text in TEXTS:
    assert tok.encode(text) == ref(text)["input_ids"], text
    assert tok.decode(tok.encode(text)) == ref.decode(ref(text)["input_ids"],
                                                      skip_special_tokens=True)
  with pytest.raises(FileNotFoundError, match="no tokenizer.model"):
    tk.SentencePieceTokenizer.from_pretrained(str(llama_like_dir.parent))


def test_openvla_space_piece_before_actions(llama_like_dir):
  """OpenVLA's inference ids (prompt ending in "Out:" + the "▁" id, 29871 in LLaMA-2) equal its
  training ids ("Out: " + actions) and fisjax's build_prompt with the fis7b template."""
  tok = tk.SentencePieceTokenizer.from_pretrained(str(llama_like_dir))
  space = tok.space_id
  assert tok.sp.id_to_piece(space) == "\u2581"
  act = tk.ActionTokenizer(tok.vocab_size, n_bins=32, text_tokenizer=tok)
  actions = np.array([[0.3, -0.7, 1.0]])
  instruction = "pick up the cup"
  # OpenVLA at inference: tokenizer("...Out:"), then append 29871 when it is not the last id.
  openvla_infer = tok.encode(TEMPLATE.format(instruction=instruction).rstrip(" ")) + [space]
  out = tk.build_prompt(tok, act, instruction, 64, TEMPLATE, actions=actions)
  n = int(out["token_mask"].sum())
  prompt_len = n - actions.size - 1
  np.testing.assert_array_equal(out["tokens"][:prompt_len], openvla_infer)
  assert out["tokens"][prompt_len - 1] == space
  np.testing.assert_array_equal(out["tokens"][prompt_len:n],
                                act.encode(actions.reshape(-1)).tolist() + [tok.eos_id])
  assert not out["target_mask"][prompt_len - 1] and out["target_mask"][prompt_len]
