"""What the command lines of cadp_gym, the policies and the benchmarks share.

Their ``--help`` texts are their modules' docstrings, written in reST for the API docs;
:func:`plain` is that text as a terminal shows it best.
"""

from __future__ import annotations

import re

__all__ = ["plain"]

# :role:`~a.b.C`, :role:`a.b.C`, :role:`title <target>`, :math:`x`: the role, an optional ~, the text
_ROLE = re.compile(r":[A-Za-z]+(?::[A-Za-z]+)?:`(~?)([^`]*)`")
_LITERAL = re.compile(r"``(.+?)``", re.DOTALL)
_INTERPRETED = re.compile(r"(?<![`\w])`([^`\n]+)`(?![`\w])")
_DIRECTIVE = re.compile(r"^[ \t]*\.\. [A-Za-z-]+::.*\n?", re.MULTILINE)  # e.g. ".. math::"
_LITERAL_BLOCK = re.compile(r"^[ \t]*::[ \t]*\n", re.MULTILINE)  # a paragraph that is just "::"
_LITERAL_MARKER = re.compile(r"(\S)::[ \t]*$", re.MULTILINE)  # "text::" ends a paragraph: "text:"


def _role(m: re.Match[str]) -> str:
    tilde, text = m.group(1), m.group(2).strip()
    titled = re.fullmatch(r"(.*?)\s*<[^<>]*>", text, re.DOTALL)
    if titled:
        return titled.group(1)
    return text.rsplit(".", 1)[-1] if tilde else text


def plain(text: str | None) -> str:
    r"""``text``, a docstring in reST, without its markup, for a terminal.

    A role keeps its text (its last dotted name after a ``~``, its title where it has one), a
    literal and interpreted text lose their back-ticks, a directive's line goes (its indented body
    stays), a paragraph's closing ``::`` becomes ``:`` and a lone ``::`` line goes::

        ``x``                      x
        :class:`~a.b.C`            C
        :func:`a.f`                a.f
        :ref:`the title <target>`  the title
        :math:`(t + 1)\,\Delta t`   (t + 1)\,\Delta t
        `x`                        x
        .. math::                  (the line goes)

    Args:
        text: the reST text; None (a module run with ``python -OO``) gives ``""``.

    Returns:
        The text without the markup, its lines and indentation otherwise unchanged.
    """
    if not text:
        return ""
    out = _ROLE.sub(_role, text)
    out = _LITERAL.sub(r"\1", out)
    out = _INTERPRETED.sub(r"\1", out)
    out = _DIRECTIVE.sub("", out)
    out = _LITERAL_BLOCK.sub("", out)
    return _LITERAL_MARKER.sub(r"\1:", out)
