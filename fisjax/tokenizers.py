"""Tokenizers: OpenVLA's action bins, a byte-level text tokenizer, SentencePiece, prompt building.

Action tokens (OpenVLA's ``ActionTokenizer``, which FiS-VLA's L_slow uses): each NORMALISED action
dimension is clipped to ``[low, high]`` and digitized against ``n_bins`` uniformly spaced edges
``bins = linspace(low, high, n_bins)``; ``d = np.digitize(x, bins)`` is in ``1 .. n_bins`` and the
token id is ``vocab_size - d``. So the ids are the LAST ``n_bins`` ids of the vocabulary, and
larger actions get *smaller* ids (``low`` -> ``vocab_size - 1``, ``high`` -> ``vocab_size -
n_bins``). Decoding maps ``d`` to the centre of bin ``d - 1`` among the ``n_bins - 1`` intervals
(``d = n_bins``, only reached at exactly ``high``, decodes as the last interval), so the round
trip error is at most half a bin width ``(high - low) / (n_bins - 1) / 2``.

With LLaMA's SentencePiece vocabulary (32000 ids) the action ids overwrite its 256 least used
pieces, as OpenVLA does; with the byte tokenizer (259 ids) they are appended after it
(``configs/tiny.py``: ``llm.vocab_size = 515 = 259 + 256``).

Text tokenizers share one interface: ``encode(text, bos=True, eos=False) -> list[int]``,
``decode(ids) -> str``, and ``vocab_size``, ``pad_id``, ``bos_id``, ``eos_id``.
"""

from __future__ import annotations

import os
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np


class ActionTokenizer:
  """OpenVLA's uniform action binning onto the last ``n_bins`` ids of the vocabulary.

  Args:
    vocab_size: the LLM's vocabulary size (``config.model.llm.vocab_size``).
    n_bins: number of bin edges (and of token ids used), 256 in OpenVLA.
    low, high: range of the normalised actions (BOUNDS_Q99 gives [-1, 1]).
    text_tokenizer: optional; if given, checks that the text ids fit in ``vocab_size`` and, for
      the byte tokenizer, that the action ids come after the text ids instead of overlapping them.
  """

  def __init__(self, vocab_size: int, n_bins: int = 256, low: float = -1.0, high: float = 1.0,
               text_tokenizer: Any = None):
    if n_bins < 2 or n_bins > vocab_size:
      raise ValueError(f"n_bins: expected 2 <= n_bins <= vocab_size={vocab_size}, got {n_bins}")
    if not high > low:
      raise ValueError(f"action range: expected low < high, got low={low}, high={high}")
    self.vocab_size = int(vocab_size)
    self.n_bins = int(n_bins)
    self.low, self.high = float(low), float(high)
    self.bins = np.linspace(self.low, self.high, self.n_bins)
    self.bin_centres = ((self.bins[:-1] + self.bins[1:]) / 2).astype(np.float32)
    if text_tokenizer is not None:
      check_vocab(text_tokenizer, self)

  @property
  def first_id(self) -> int:
    """The smallest action token id (``vocab_size - n_bins``)."""
    return self.vocab_size - self.n_bins

  @property
  def bin_width(self) -> float:
    return (self.high - self.low) / (self.n_bins - 1)

  def encode(self, actions) -> np.ndarray:
    """Normalised actions ``[..., A]`` (any float array) -> int32 token ids ``[..., A]``."""
    actions = np.asarray(actions, np.float64)
    if not np.isfinite(actions).all():
      raise ValueError(f"actions: expected finite normalised actions, got "
                       f"{int((~np.isfinite(actions)).sum())} non-finite values in shape "
                       f"{list(actions.shape)}")
    digitized = np.digitize(np.clip(actions, self.low, self.high), self.bins)  # 1 .. n_bins
    return (self.vocab_size - digitized).astype(np.int32)

  def decode(self, ids):
    """Token ids ``[..., A]`` -> float32 bin centres ``[..., A]``.

    NumPy in, NumPy out; a JAX array (or a tracer, inside ``jit``) gives a JAX array. Ids that
    are not action tokens decode to the nearest end of the range (as OpenVLA's clip does).
    """
    if isinstance(ids, jax.Array):
      idx = jnp.clip(self.vocab_size - ids.astype(jnp.int32) - 1, 0, self.n_bins - 2)
      return jnp.asarray(self.bin_centres)[idx]
    ids = np.asarray(ids)
    idx = np.clip(self.vocab_size - ids.astype(np.int64) - 1, 0, self.n_bins - 2)
    return self.bin_centres[idx]

  def is_action_token(self, ids):
    """True where ``ids`` are action token ids (NumPy or JAX, like ``decode``)."""
    xp = jnp if isinstance(ids, jax.Array) else np
    ids = xp.asarray(ids)
    return (ids >= self.first_id) & (ids < self.vocab_size)


class ByteTokenizer:
  """UTF-8 bytes as tokens, for small configs: pad 0, bos 1, eos 2, byte b -> b + 3 (259 ids)."""

  pad_id, bos_id, eos_id = 0, 1, 2
  offset = 3
  vocab_size = 259

  def encode(self, text: str, bos: bool = True, eos: bool = False) -> list[int]:
    ids = [b + self.offset for b in text.encode("utf-8")]
    return [self.bos_id] * bos + ids + [self.eos_id] * eos

  def decode(self, ids) -> str:
    """Bytes back to text; specials and ids past the byte range (action tokens) are skipped."""
    data = bytes(int(i) - self.offset for i in np.asarray(ids).reshape(-1)
                 if self.offset <= int(i) < self.vocab_size)
    return data.decode("utf-8", errors="replace")


class SentencePieceTokenizer:
  """A LLaMA ``tokenizer.model`` through the ``sentencepiece`` package (same ids as LLaMA's).

  LLaMA's model has unk 0, bos 1, eos 2 and no pad piece; ``pad_id`` defaults to the model's pad
  id if it has one, else 0 (padding is marked by ``token_mask``, so its id never matters).
  :meth:`from_pretrained` finds the model in a checkpoint directory (Hugging Face LLaMA-2 and
  OpenVLA directories hold it as ``tokenizer.model``).

  OpenVLA's prompt (and so that of checkpoints fine-tuned from it): training tokenised
  ``"In: What action should the robot take to {instruction}?\nOut: " + actions + "</s>"``, and
  LLaMA's model keeps whitespace (``remove_extra_whitespaces: false``), so the space after
  ``"Out:"`` becomes the bare piece ``"▁"`` (:attr:`space_id`, 29871 in LLaMA-2) right before the
  action tokens; OpenVLA's ``predict_action`` appends 29871 to the prompt for the same reason.
  A prompt template ending in ``"Out: "`` (``configs/fis7b.py``) gives exactly those ids here,
  since :func:`build_prompt` encodes the prompt text on its own and appends the action ids.

  Args:
    model_path: path to the SentencePiece model file.
    pad_id: override for the pad id.
  """

  def __init__(self, model_path: str, pad_id: int | None = None):
    import sentencepiece  # noqa: PLC0415

    if not os.path.isfile(model_path):
      raise FileNotFoundError(f"sentencepiece model not found: {model_path!r}")
    self.model_path = model_path
    self.sp = sentencepiece.SentencePieceProcessor(model_file=model_path)
    self.vocab_size = int(self.sp.get_piece_size())
    self.bos_id = int(self.sp.bos_id())
    self.eos_id = int(self.sp.eos_id())
    if pad_id is None:
      pad_id = self.sp.pad_id() if self.sp.pad_id() >= 0 else 0
    self.pad_id = int(pad_id)

  MODEL_FILE = "tokenizer.model"

  @classmethod
  def from_pretrained(cls, path: str, pad_id: int | None = None) -> SentencePieceTokenizer:
    """From a model file, or a checkpoint directory holding ``tokenizer.model``."""
    path = os.path.expanduser(os.fspath(path))
    if os.path.isdir(path):
      file = os.path.join(path, cls.MODEL_FILE)
      if not os.path.isfile(file):
        raise FileNotFoundError(f"{path}: no {cls.MODEL_FILE} (the SentencePiece model of a "
                                "LLaMA / OpenVLA checkpoint directory)")
      path = file
    return cls(path, pad_id=pad_id)

  @property
  def space_id(self) -> int:
    """The id of the bare whitespace piece ``"▁"`` (29871 in LLaMA-2; see the class docstring)."""
    i = int(self.sp.piece_to_id("\u2581"))
    if self.sp.id_to_piece(i) != "\u2581":
      raise ValueError(f"{self.model_path}: the model has no bare whitespace piece")
    return i

  def encode(self, text: str, bos: bool = True, eos: bool = False) -> list[int]:
    ids = list(self.sp.encode(text, out_type=int))
    return [self.bos_id] * bos + ids + [self.eos_id] * eos

  def decode(self, ids) -> str:
    """Ids back to text (control pieces such as bos/eos are dropped by SentencePiece).

    Action ids are ordinary pieces of LLaMA's vocabulary: strip them first with
    ``ActionTokenizer.is_action_token`` if the sequence has any.
    """
    return self.sp.decode([int(i) for i in np.asarray(ids).reshape(-1)])


TextTokenizer = ByteTokenizer | SentencePieceTokenizer


def check_vocab(text_tokenizer, action_tokenizer: ActionTokenizer) -> None:
  """Checks that text ids fit in the LLM vocabulary and (byte tokenizer) miss the action ids."""
  v = action_tokenizer.vocab_size
  if text_tokenizer.vocab_size > v:
    raise ValueError(f"llm.vocab_size: the {type(text_tokenizer).__name__} has "
                     f"{text_tokenizer.vocab_size} ids, more than llm.vocab_size={v}")
  if isinstance(text_tokenizer, ByteTokenizer):
    need = text_tokenizer.vocab_size + action_tokenizer.n_bins
    if v < need:
      raise ValueError(f"llm.vocab_size: expected at least {need} = {text_tokenizer.vocab_size} "
                       f"byte-tokenizer ids + {action_tokenizer.n_bins} action bins (they must "
                       f"not overlap), got {v}")


def _model_config(config):
  """Accepts ``config.model`` or the whole config."""
  return config if "text" in config else config.model


def make_text_tokenizer(model_config) -> ByteTokenizer | SentencePieceTokenizer:
  """The text tokenizer ``config.model.text`` names.

  ``text.tokenizer == "byte"`` gives :class:`ByteTokenizer`; ``"sentencepiece"`` loads
  ``text.sentencepiece_model`` (a LLaMA ``tokenizer.model``, or a checkpoint directory holding
  one), with ``text.pad_id`` if set.
  """
  text = _model_config(model_config).text
  if text.tokenizer == "byte":
    return ByteTokenizer()
  if text.tokenizer == "sentencepiece":
    path = text.get("sentencepiece_model", "")
    if path and os.path.isdir(os.path.expanduser(path)):
      return SentencePieceTokenizer.from_pretrained(path, pad_id=text.get("pad_id", None))
    if not path or not os.path.isfile(os.path.expanduser(path)):
      raise FileNotFoundError(
          f"model.text.sentencepiece_model: expected the path of a SentencePiece model file "
          f"(LLaMA-2's tokenizer.model) for model.text.tokenizer='sentencepiece', got {path!r}"
          + (" (no such file)" if path else ""))
    return SentencePieceTokenizer(os.path.expanduser(path), pad_id=text.get("pad_id", None))
  raise ValueError(f"model.text.tokenizer: expected 'byte' or 'sentencepiece', got "
                   f"{text.tokenizer!r}")


def make_tokenizers(model_config):
  """``(text_tokenizer, action_tokenizer)`` from ``config.model``, with the vocabulary checked."""
  cfg = _model_config(model_config)
  text = make_text_tokenizer(cfg)
  bins = cfg.action_tokens
  action = ActionTokenizer(cfg.llm.vocab_size, bins.n_bins, bins.low, bins.high,
                           text_tokenizer=text)
  return text, action


def build_prompt(text_tokenizer, action_tokenizer: ActionTokenizer, instruction: str,
                 max_len: int, prompt_template: str = "{instruction}\n", plan: str | None = None,
                 actions: np.ndarray | None = None) -> dict[str, np.ndarray]:
  """One right-padded token sequence: prompt, then the targets that L_slow predicts.

  Layout: ``bos + prompt_template.format(instruction=...) + [plan + " "] + [action tokens of
  actions.reshape(-1)] + [eos if there are targets]``, padded with ``pad_id`` to ``max_len``.

  Args:
    text_tokenizer: a ByteTokenizer or SentencePieceTokenizer.
    action_tokenizer: the ActionTokenizer.
    instruction: the language instruction.
    max_len: sequence length (``config.model.text.max_len``).
    prompt_template: ``config.model.text.prompt``.
    plan: optional sub-task plan text (a target).
    actions: optional normalised actions ``[Hc, A]`` (targets, row-major).

  Returns:
    ``tokens`` int32 ``[max_len]``, ``token_mask`` bool ``[max_len]`` (True on real tokens),
    ``target_mask`` bool ``[max_len]`` (True on plan, action and eos tokens).

  Raises:
    ValueError: if the sequence is longer than ``max_len`` (never truncated silently).
  """
  prompt = [text_tokenizer.bos_id] + text_tokenizer.encode(
      prompt_template.format(instruction=instruction), bos=False)
  targets: list[int] = []
  if plan:
    targets += text_tokenizer.encode(plan + " ", bos=False)
  if actions is not None:
    targets += action_tokenizer.encode(np.asarray(actions).reshape(-1)).tolist()
  if targets:
    targets.append(text_tokenizer.eos_id)
  n = len(prompt) + len(targets)
  if n > max_len:
    raise ValueError(f"instruction {instruction!r}: the prompt ({len(prompt)} tokens) and targets "
                     f"({len(targets)} tokens) need {n} tokens, more than max_len={max_len} "
                     "(model.text.max_len)")
  tokens = np.full(max_len, text_tokenizer.pad_id, np.int32)
  tokens[:n] = prompt + targets
  token_mask = np.arange(max_len) < n
  target_mask = token_mask & (np.arange(max_len) >= len(prompt))
  return {"tokens": tokens, "token_mask": token_mask, "target_mask": target_mask}
