"""A paired comparison of two methods: how configs write it, how summaries key it.

Configs declare comparisons as ``"a:b"`` (``evaluation.primary``, a robustness study's
``comparisons``); summaries key their paired tests as ``"a_vs_b"``; tables and plots label them
``"a − b"`` (the difference reported: negative = ``a`` needs fewer actions per target).
"""

from __future__ import annotations

from typing import NamedTuple

__all__ = ["Comparison"]

_SEP = "_vs_"


class Comparison(NamedTuple):
    """Method ``a`` against method ``b`` (a tuple ``(a, b)``)."""

    a: str
    b: str

    @classmethod
    def parse(cls, text: str, where: str = "comparison") -> Comparison:
        """``"a:b"`` as a config writes it.

        Raises
        ------
        ValueError
            Naming ``where``, if ``text`` is not two different method names around one ``:``.
        """
        a, sep, b = str(text).partition(":")
        if not sep or not a or not b or a == b or ":" in b:
            raise ValueError(f"{where} {text!r}: write two methods as 'a:b'")
        return cls(a, b)

    @classmethod
    def from_key(cls, key: str) -> Comparison:
        """The comparison a summary keys as ``"a_vs_b"`` (method names never hold ``_vs_``)."""
        a, sep, b = key.partition(_SEP)
        if not sep:
            raise ValueError(f"{key!r} is not a comparison key ('a{_SEP}b')")
        return cls(a, b)

    @property
    def key(self) -> str:
        """How summaries key it: ``"a_vs_b"``."""
        return f"{self.a}{_SEP}{self.b}"

    @property
    def label(self) -> str:
        """How tables and plots show it: ``"a − b"``."""
        return f"{self.a} − {self.b}"
