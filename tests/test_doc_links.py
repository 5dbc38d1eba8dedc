"""Every pointer in the docs resolves: README.md and docs/**/*.md name only files and folders the repository has.

Three kinds of pointer are checked against the files git tracks (and the folders that hold them), so a pointer to
something that exists only on one machine fails too:

- a relative Markdown link or image, ``[text](path)`` or ``[text](path#anchor)``, resolved from the doc's folder
  (web links, ``mailto:`` and pure ``#anchor`` links are not files);
- a backticked repository path, ``model/prior.py``, ``checkpoints/aloha``, ``data/aloha/seen/``: an inline code span
  whose content, or whose first word when it is a command (``recipes/run.py --print``), starts with a top-level
  folder and a slash, or is a top-level file (``Makefile``, ``pyproject.toml``). A ``:LINE``, ``::name`` or
  ``#anchor`` suffix and a trailing slash are stripped. A bare top-level folder name (`model`, `data`) is a word
  as often as a path and is not checked;
- a bare file path in prose or a command, ``top-folder/.../name.py`` (or .md, .sh, .json, .toml, .proto, .yaml,
  .yml, .csv), not preceded by another path segment, so ``runs/x/model/a.json`` is not read as ``model/a.json``.

Skipped: paths with a glob or a placeholder (``*``, ``?``, ``<``, ``{``, ``$``, ``...``, an all-capitals segment
such as ``NAME``), and paths git ignores (``runs/``, ``data/scale/logs/``, scratch output): those may be named as
where a command writes, never as a committed source. Links inside fenced code blocks are not links; code blocks
are read for bare file paths only.
"""
from __future__ import annotations

import re
import subprocess
from pathlib import Path, PurePosixPath
from urllib.parse import unquote

import pytest

ROOT = Path(__file__).resolve().parents[1]

BARE_EXTENSIONS = ("py", "md", "sh", "json", "toml", "proto", "yaml", "yml", "csv")
LINK = re.compile(r"!?\[(?:[^\]\\]|\\.)*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
REFERENCE_LINK = re.compile(r"^\s{0,3}\[[^\]]+\]:\s*<?(\S+?)>?(?:\s+.*)?$")
CODE_SPAN = re.compile(r"(`+)(.+?)(?<!`)\1(?!`)")
FENCE = re.compile(r"^\s{0,3}(```|~~~)")
SCHEME = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*:")
PLACEHOLDER = re.compile(r"[*?<>{}\[\]$]|\.\.\.|…")
CAPITALS_SEGMENT = re.compile(r"^[A-Z][A-Z0-9_]+$")
SUFFIX = re.compile(r"(::.*|:\d[\d,-]*|:L?\d.*|#.*)$")


def _git(*args: str, stdin: str | None = None) -> str:
    try:
        got = subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, input=stdin)
    except FileNotFoundError:
        pytest.skip("git is not installed: the tracked files cannot be listed")
    if got.returncode not in (0, 1):  # check-ignore exits 1 when nothing is ignored
        pytest.skip(f"not a git checkout ({got.stderr.strip()})")
    return got.stdout


class Repository:
    """The tracked files, the folders that hold them, and what a path mention may start with."""

    def __init__(self) -> None:
        self.files = {line for line in _git("ls-files", "-z").split("\0") if line}
        # a file deleted in the working tree but not yet in the index is gone for a reader
        self.files = {f for f in self.files if (ROOT / f).exists()}
        self.folders = {str(PurePosixPath(f).parents[i]) for f in self.files
                        for i in range(len(PurePosixPath(f).parents) - 1)}
        self.top_folders = {f.split("/")[0] for f in self.files if "/" in f}
        self.top_files = {f for f in self.files if "/" not in f}
        tops = "|".join(re.escape(t) for t in sorted(self.top_folders, key=len, reverse=True))
        extensions = "|".join(BARE_EXTENSIONS)
        self.bare = re.compile(rf"(?<![\w./-])(?:{tops})/[\w./-]+\.(?:{extensions})\b")

    def exists(self, path: str) -> bool:
        return path in self.files or path in self.folders

    def ignored(self, paths: set[str]) -> set[str]:
        if not paths:
            return set()
        out = _git("check-ignore", "--no-index", "--stdin", stdin="\n".join(sorted(paths)) + "\n")
        return {line for line in out.splitlines() if line}


def doc_files(repo: Repository) -> list[str]:
    return sorted(f for f in repo.files if f == "README.md" or (f.startswith("docs/") and f.endswith(".md")))


def _path_in_code_span(span: str, repo: Repository) -> str | None:
    """The repository path a code span names, or None when it names none."""
    words = span.strip().split()
    if not words:
        return None
    word = words[0].rstrip(",;")
    head = word.split("/")[0]
    if "/" in word and head in repo.top_folders:
        return word
    if SUFFIX.sub("", word) in repo.top_files:
        return word
    return None


def _clean(path: str) -> str | None:
    """The path with its suffix stripped, or None when it is a pattern or a placeholder."""
    path = SUFFIX.sub("", path).rstrip("/")
    if not path or PLACEHOLDER.search(path):
        return None
    if any(CAPITALS_SEGMENT.match(part) for part in path.split("/")):
        return None
    return path


def _link_target(doc: str, target: str) -> str | None:
    """The repository path a link target names, relative to the root; None for a web link or a pure anchor."""
    if target.startswith("#") or SCHEME.match(target):
        return None
    target = unquote(target.split("#")[0].split("?")[0])
    if not target:
        return None
    if target.startswith("/"):
        joined = PurePosixPath(target.lstrip("/"))
    else:
        joined = PurePosixPath(doc).parent / target
    parts: list[str] = []
    for part in joined.parts:
        if part == "..":
            if not parts:
                return "../" + target  # outside the repository: never resolves
            parts.pop()
        elif part != ".":
            parts.append(part)
    return "/".join(parts).rstrip("/") or "."


def mentions(doc: str, text: str, repo: Repository) -> list[tuple[int, str, str]]:
    """(line, kind, path) for every pointer in one doc, the path relative to the repository root."""
    found: list[tuple[int, str, str]] = []
    fenced = False
    for number, line in enumerate(text.splitlines(), 1):
        if FENCE.match(line):
            fenced = not fenced
            continue
        seen: set[str] = set()
        if not fenced:
            for match in list(LINK.finditer(line)) + list(filter(None, [REFERENCE_LINK.match(line)])):
                target = _link_target(doc, match.group(1))
                if target is not None:
                    found.append((number, "link", target))
            for match in CODE_SPAN.finditer(line):
                path = _path_in_code_span(match.group(2), repo)
                if path is not None and (clean := _clean(path)) is not None:
                    found.append((number, "path", clean))
                    seen.add(clean)
        for match in repo.bare.finditer(line):
            clean = _clean(match.group(0))
            if clean is not None and clean not in seen:
                found.append((number, "path", clean))
                seen.add(clean)
    return found


def _misses(repo: Repository) -> list[str]:
    pointers = [(doc, number, kind, path) for doc in doc_files(repo)
                for number, kind, path in mentions(doc, (ROOT / doc).read_text(encoding="utf-8"), repo)]
    missing = {path for _, _, _, path in pointers if not repo.exists(path)}
    outputs = repo.ignored({p for p in missing if not p.startswith("../")})
    return [f"{doc}:{number}: {kind} {path}" for doc, number, kind, path in pointers
            if path in missing and path not in outputs]


def test_every_doc_pointer_resolves():
    misses = _misses(Repository())
    assert not misses, f"{len(misses)} doc pointers name nothing in the repository:\n" + "\n".join(misses)


# --- the reader itself: what counts as a pointer ---

@pytest.fixture(scope="module")
def repo() -> Repository:
    return Repository()


def test_links_resolve_from_the_doc_folder(repo):
    got = mentions("docs/RESULTS.md", "![plot](displacement/target.png) [p](../protocol/contextflow.proto#L3)", repo)
    assert got == [(1, "link", "docs/displacement/target.png"), (1, "link", "protocol/contextflow.proto")]


def test_web_links_and_anchors_are_not_files(repo):
    text = "[a](https://x.org/model/a.py) [b](mailto:x@y.z) [c](#setup) [d](http://h/docs/X.md)"
    assert mentions("README.md", text, repo) == []


def test_code_span_paths_lose_their_suffixes(repo):
    text = "`model/prior.py:42` `tests/test_x.py::test_y` `data/aloha/seen/` `recipes/run.py --print` `Makefile`"
    assert [p for _, _, p in mentions("README.md", text, repo)] == [
        "model/prior.py", "tests/test_x.py", "data/aloha/seen", "recipes/run.py", "Makefile"]


def test_words_patterns_and_placeholders_are_not_paths(repo):
    text = "`model` `data` `retarget: localize` `model/<name>.py` `runs/NAME/x` `docs/*.md` `bench/{a,b}.sh` `x/y.py`"
    assert mentions("README.md", text, repo) == []


def test_bare_paths_in_prose_and_code_blocks(repo):
    text = "see model/flow.py, then\n```\npython bench/serve_bench.py --out runs/x/model/out.json\n```"
    assert mentions("README.md", text, repo) == [(1, "path", "model/flow.py"), (3, "path", "bench/serve_bench.py")]


def test_ignored_outputs_are_not_misses(repo):
    assert repo.ignored({"runs/x/results.json", "model/gone.py"}) == {"runs/x/results.json"}
