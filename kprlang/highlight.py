"""Syntax highlighting of .kpr files: a Pygments lexer (``kpr``, for ``*.kpr``).

Registered through the ``pygments.lexers`` entry point, so Sphinx, MkDocs and ``pygmentize`` colour
```` ```kpr ```` code blocks once kprlang is installed with the ``docs`` extra::

    pygmentize -l kpr -f terminal knowledge/goalgrid.kpr

Pygments is imported here only: nothing on ``kprc check``'s path imports this module. Editors get the
same colours from ``editors/kpr.tmLanguage.json`` (a TextMate grammar); tests keep the two, and both
keyword lists, in step with ``grammars/kpr.lark``.

The keywords are contextual, as in the grammar (lark's contextual lexer reads ``main`` in ``targets =
[main, self]`` as a name): a declaration keyword counts as one where it starts a declaration (followed
by its name, or ``experiment`` by ``{``), ``reward`` and ``policy`` where ``=`` follows them.

Token types: declaration keywords `Keyword.Declaration`, ``reward``/``policy`` `Keyword`; task names,
declared or in a formula, `Name.Class`; formula names `Name.Label`; env and rule-set names
`Name.Namespace`; events (declared, or in a reward) `Name.Function`; calls (``train(...)``,
``checkpoint(...)``, ``sample(...)``) `Name.Builtin`; keys before ``=`` `Name.Attribute`; operators
(``<-> -> | & ! + - * =``) `Operator`; strings, their escapes, numbers and comments as usual.
"""

from __future__ import annotations

from pygments.lexer import RegexLexer, bygroups, default, include
from pygments.token import Comment, Keyword, Name, Number, Operator, Punctuation, String, Whitespace

_NAME = r"[A-Za-z_][A-Za-z0-9_]*"
_LOGICAL = r"<->|->|[|&!]"  # before `-`


class KprLexer(RegexLexer):
    """The .kpr knowledge language of Knowledge-based Policy Recycling."""

    name = "kpr"
    aliases = ["kpr"]
    filenames = ["*.kpr"]
    mimetypes = ["text/x-kpr"]

    tokens = {
        "space": [
            (r"\s+", Whitespace),
            (r"#[^\n]*", Comment.Single),
        ],
        "literals": [
            (r'"', String.Double, "string"),
            (r"(\d+\.\d*|\.\d+)([eE][+-]?\d+)?|\d+[eE][+-]?\d+", Number.Float),
            (r"\d+", Number.Integer),
        ],
        "string": [
            (r'[^"\\\n]+', String.Double),
            (r"\\.", String.Escape),
            (r'"', String.Double, "#pop"),
        ],
        "root": [
            include("space"),
            include("literals"),
            (rf"(rules)(\s+)({_NAME})(\s*)(\{{)",
             bygroups(Keyword.Declaration, Whitespace, Name.Namespace, Whitespace, Punctuation), "formulas"),
            (rf"(env|rules)(\s+)({_NAME})", bygroups(Keyword.Declaration, Whitespace, Name.Namespace)),
            (rf"(main|task)(\s+)({_NAME})", bygroups(Keyword.Declaration, Whitespace, Name.Class)),
            (rf"(event)(\s+)({_NAME})", bygroups(Keyword.Declaration, Whitespace, Name.Function)),
            (r"experiment(?=\s*\{)", Keyword.Declaration),
            (r"(reward)(\s*)(=)", bygroups(Keyword, Whitespace, Operator), "reward"),
            (r"(policy)(\s*)(=)", bygroups(Keyword, Whitespace, Operator)),
            (rf"{_NAME}(?=\s*\()", Name.Builtin),
            (rf"{_NAME}(?=\s*=)", Name.Attribute),
            (_NAME, Name),
            (_LOGICAL, Operator),
            (r"[-+*=]", Operator),
            (r"[{}\[\](),:]", Punctuation),
        ],
        "formulas": [  # the body of `rules NAME { ... }`
            include("space"),
            (rf"({_NAME})(\s*)(:)", bygroups(Name.Label, Whitespace, Punctuation)),
            (_NAME, Name.Class),
            (_LOGICAL, Operator),
            (r"[()]", Punctuation),
            (r"\}", Punctuation, "#pop"),
        ],
        "reward": [  # after `reward =`: events, numbers, + - *; ends where anything else starts
            include("space"),
            include("literals"),
            (rf"({_NAME})(\s*)(\()", bygroups(Name.Function, Whitespace, Punctuation), "arguments"),
            (rf"(?!policy\s*=){_NAME}", Name.Function),
            (r"[-+*]", Operator),
            default("#pop"),
        ],
        "arguments": [  # an event's, in a reward
            include("space"),
            include("literals"),
            (rf"{_NAME}(?=\s*=)", Name.Attribute),
            (_NAME, Name),
            (r"[-=]", Operator),
            (r",", Punctuation),
            (r"\)", Punctuation, "#pop"),
        ],
    }

