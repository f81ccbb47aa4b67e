"""The env's default ``LANG_EMB`` when no language encoder is passed: a hashed bag of words.

:class:`HashedBagOfWords` needs no model and no download, and maps the same instruction to the same
vector on every machine (feature hashing, Weinberger et al. 2009: each word and each pair of adjacent
words adds ±1 to one of ``dim`` buckets chosen by its BLAKE2b digest; the vector is L2-normalised).
It lets ``envs.make_env(task)`` run on its own; it is **not** the encoder a policy is trained with.
A trained policy reads the embeddings of ``dnact_rl.features.language.make_language_encoder(cfg.features)``
(all-MiniLM-L6-v2, 384-d): pass that as ``language_encoder`` (``dnact_rl.evaluation.make_env_factory``
does). The default size, :data:`HASHED_LANGUAGE_DIM` = 64, differs from MiniLM's and CLIP's, so a policy
handed the stand-in fails on the shape instead of acting on the wrong embedding.
"""
from __future__ import annotations

import hashlib
import re

import torch

#: Size of the stand-in embedding (not 384 / 512: see the module docstring).
HASHED_LANGUAGE_DIM = 64

_WORD = re.compile(r"[a-z0-9]+")


class HashedBagOfWords:
    """``encoder(texts: list[str]) -> (B, dim)`` float32: hashed words and word pairs, L2-normalised.

    Lower-cased, split on anything that is not a letter or a digit; an instruction without words maps to
    zeros. Deterministic across processes and machines (no Python ``hash`` salt).
    """

    name = "hashed-bag-of-words"

    def __init__(self, dim: int = HASHED_LANGUAGE_DIM) -> None:
        if int(dim) < 1:
            raise ValueError(f"expected a positive embedding size dim, got {dim!r}")
        self.dim = int(dim)

    def _bucket(self, token: str) -> tuple[int, float]:
        d = int.from_bytes(hashlib.blake2b(token.encode(), digest_size=8).digest(), "little")
        return d % self.dim, (1.0 if (d >> 63) & 1 else -1.0)

    def __call__(self, texts: list[str]) -> torch.Tensor:
        if isinstance(texts, str) or not all(isinstance(t, str) for t in texts):
            raise TypeError(f"expected a list of strings, got {texts!r:.200}")
        out = torch.zeros(len(texts), self.dim)
        for i, text in enumerate(texts):
            words = _WORD.findall(text.lower())
            for token in words + [f"{a} {b}" for a, b in zip(words, words[1:])]:
                j, sign = self._bucket(token)
                out[i, j] += sign
        return torch.nn.functional.normalize(out, dim=-1)

    def __repr__(self) -> str:
        return f"HashedBagOfWords(dim={self.dim})"
