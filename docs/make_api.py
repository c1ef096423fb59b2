"""Generates the API reference, one Markdown page per module, from the package's docstrings.

    python docs/make_api.py                 # writes docs/api/<module>.md and docs/api/index.md
    python docs/make_api.py --check         # exit 1 if the committed pages are out of date
    python docs/make_api.py --out /tmp/api  # elsewhere

For every module of ``dreamsteer_jax`` (found with ``pkgutil``, imported for real): its docstring,
its public constants, and its public functions and classes (defined in that module, or listed in
its ``__all__``) with signatures, docstrings, dataclass fields, methods and properties, each with
a link to its source line. A module that fails to import gets a page saying why, so one broken
optional dependency never hides the rest. Output is deterministic (sorted, no memory addresses).
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import importlib
import inspect
import os
import pkgutil
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
os.environ.setdefault("JAX_PLATFORMS", "cpu")  # importing the package must not claim an accelerator
PACKAGE = "dreamsteer_jax"
DEFAULT_OUT = ROOT / "docs" / "api"
MAX_REPR = 90


# ----------------------------------------------------------------------------- text helpers
def _clean_repr(value) -> str:
    try:
        text = repr(value)
    except Exception:  # noqa: BLE001 - a repr that fails must not stop the docs
        text = f"<{type(value).__name__}>"
    text = re.sub(r" at 0x[0-9a-fA-F]+", "", text)
    text = re.sub(r"\s+", " ", text)
    return text if len(text) <= MAX_REPR else text[: MAX_REPR - 3] + "..."


def _annotation(ann) -> str:
    if ann is inspect.Parameter.empty:
        return ""
    if isinstance(ann, str):
        return ann
    return inspect.formatannotation(ann)


def _escape(text: str) -> str:
    """Escapes tag-looking ``<name`` outside backtick spans (prose only), which Markdown renderers
    would otherwise swallow as HTML."""
    parts = text.split("`")
    for i in range(0, len(parts), 2):
        parts[i] = re.sub(r"<(?=[A-Za-z/!?])", "&lt;", parts[i])
    return "`".join(parts)


def render_docstring(doc: str | None) -> str:
    """Prose paragraphs stay Markdown; indented or structured ones (argument lists, aligned
    tables, reST ``::`` blocks) become fenced text so their line breaks survive."""
    if not doc:
        return "*(no docstring)*\n"
    paragraphs = re.split(r"\n\s*\n", inspect.cleandoc(doc))
    out, literal_next = [], False
    for para in paragraphs:
        lines = para.splitlines()
        structured = (literal_next or any(ln[:1].isspace() for ln in lines)
                      or any(re.match(r"^[-*] ", ln) for ln in lines))
        if structured:
            out.append("```text\n" + para.rstrip() + "\n```")
        else:
            body = para[:-1] if para.endswith("::") else para
            out.append(_escape(" ".join(ln.strip() for ln in body.splitlines())))
        literal_next = para.rstrip().endswith("::")
    return "\n\n".join(out) + "\n"


def signature(obj, name: str, skip_self: bool = False) -> str:
    try:
        sig = inspect.signature(obj)
    except (TypeError, ValueError):
        return f"{name}(...)"
    params, seen_kwonly = [], False
    for i, p in enumerate(sig.parameters.values()):
        if skip_self and i == 0 and p.name in ("self", "cls"):
            continue
        prefix = ""
        if p.kind is p.VAR_POSITIONAL:
            prefix, seen_kwonly = "*", True
        elif p.kind is p.VAR_KEYWORD:
            prefix = "**"
        elif p.kind is p.KEYWORD_ONLY and not seen_kwonly:
            params.append("*")
            seen_kwonly = True
        text = prefix + p.name
        ann = _annotation(p.annotation)
        if ann:
            text += f": {ann}"
        if p.default is not inspect.Parameter.empty:
            text += (" = " if ann else "=") + _clean_repr(p.default)
        params.append(text)
    ret = _annotation(sig.return_annotation)
    ret = f" -> {ret}" if ret else ""
    one_line = f"{name}({', '.join(params)}){ret}"
    if len(one_line) <= 100:
        return one_line
    return f"{name}(\n" + "".join(f"    {p},\n" for p in params) + f"){ret}"


def _source_link(obj, out_dir: Path) -> str:
    try:
        obj = inspect.unwrap(obj)
        path = Path(inspect.getsourcefile(obj)).resolve()
        line = inspect.getsourcelines(obj)[1]
        rel = os.path.relpath(path, out_dir.resolve())
    except (TypeError, OSError, ValueError):
        return ""
    return f" [source]({Path(rel).as_posix()}#L{line})"


# ----------------------------------------------------------------------------- members
def _defined_here(mod, name: str, obj) -> bool:
    exported = getattr(mod, "__all__", None)
    if exported is not None:
        return name in exported
    return not name.startswith("_") and getattr(obj, "__module__", None) == mod.__name__


def _assigned_names(mod) -> set[str]:
    """Names the module's own top-level code assigns (imported constants are not its own)."""
    try:
        tree = ast.parse(inspect.getsource(mod))
    except (OSError, TypeError, SyntaxError):
        return set()
    names = set()
    for node in tree.body:
        if isinstance(node, ast.Assign):
            targets = node.targets
        elif isinstance(node, ast.AnnAssign):
            targets = [node.target]
        else:
            continue
        for t in targets:
            for n in ast.walk(t):
                if isinstance(n, ast.Name):
                    names.add(n.id)
    return names


def _is_constant(name: str, obj) -> bool:
    plain = not (inspect.isclass(obj) or callable(obj) or inspect.ismodule(obj))
    return name.isupper() and not name.startswith("_") and plain


def _constant_text(obj) -> str:
    if isinstance(obj, dict):
        keys = ", ".join(_clean_repr(k) for k in list(obj)[:12]) + (", ..." if len(obj) > 12 else "")
        return f"dict with keys {keys}"
    return _clean_repr(obj)


def _class_members(cls):
    """(kind, name, object) of the public methods/properties the class itself defines."""
    items = []
    for name, raw in cls.__dict__.items():
        if name.startswith("_") and name != "__call__":
            continue
        if isinstance(raw, property):
            items.append(("property", name, raw.fget))
        elif isinstance(raw, (classmethod, staticmethod)):
            items.append(("classmethod" if isinstance(raw, classmethod) else "staticmethod", name, raw.__func__))
        elif inspect.isfunction(raw) and raw.__module__ == cls.__module__:  # not library-generated (replace, ...)
            items.append(("method", name, raw))
    return items


def _dataclass_fields(cls) -> list[str]:
    if not dataclasses.is_dataclass(cls):
        return []
    rows = []
    for f in dataclasses.fields(cls):
        if f.name.startswith("_"):
            continue
        if f.default is not dataclasses.MISSING:
            default = _clean_repr(f.default)
        elif f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
            default = f"{getattr(f.default_factory, '__name__', 'factory')}()"
        else:
            default = ""
        ann = _annotation(f.type).replace("|", "\\|")
        rows.append(f"| `{f.name}` | `{ann}` | {'`' + default.replace('|', chr(92) + '|') + '`' if default else ''} |")
    return rows


def render_class(name: str, cls, out_dir: Path) -> str:
    bases = [b.__name__ for b in cls.__bases__ if b is not object]
    head = f"### class `{name}`" + (f"({', '.join(bases)})" if bases else "")
    parts = [head + _source_link(cls, out_dir), ""]
    if not dataclasses.is_dataclass(cls) and "__init__" in cls.__dict__:
        parts += ["```python", signature(cls.__init__, name, skip_self=True), "```", ""]
    parts.append(render_docstring(cls.__doc__ if "__doc__" in cls.__dict__ else None))
    fields = _dataclass_fields(cls)
    if fields:
        parts += ["| field | type | default |", "| --- | --- | --- |", *fields, ""]
    for kind, mname, fn in _class_members(cls):
        label = f"`{name}.{mname}`" + ("" if kind == "method" else f" ({kind})")
        parts.append(f"#### {label}")
        parts.append("")
        if kind != "property":
            parts += ["```python", signature(fn, mname, skip_self=kind == "method" or kind == "classmethod"), "```", ""]
        parts.append(render_docstring(fn.__doc__))
    return "\n".join(parts)


def render_function(name: str, fn, out_dir: Path) -> str:
    return "\n".join([f"### `{name}`" + _source_link(fn, out_dir), "", "```python", signature(fn, name), "```", "",
                      render_docstring(fn.__doc__)])


def page_name(modname: str) -> str:
    return "package" if modname == PACKAGE else modname.removeprefix(PACKAGE + ".")


def render_module(modname: str, out_dir: Path) -> tuple[str, str]:
    """(page text, one-line summary) of one module."""
    try:
        mod = importlib.import_module(modname)
    except Exception as e:  # noqa: BLE001 - an optional dependency may be missing
        msg = f"could not import: {type(e).__name__}: {e}"
        return f"# `{modname}`\n\n*{_escape(msg)}*\n", msg
    doc = inspect.getdoc(mod) or ""
    summary = doc.strip().splitlines()[0] if doc.strip() else ""
    src = getattr(mod, "__file__", None)
    link = f" ([source]({Path(os.path.relpath(src, out_dir.resolve())).as_posix()}))" if src else ""
    parts = [f"# `{modname}`{link}", "", "[API index](index.md)", "", render_docstring(doc) if doc else ""]
    consts, classes, functions = [], [], []
    own = _assigned_names(mod)
    for name, obj in sorted(vars(mod).items()):
        if _is_constant(name, obj) and name in own:
            consts.append((name, obj))
        elif inspect.isclass(obj) and _defined_here(mod, name, obj):
            classes.append((name, obj))
        elif callable(obj) and not inspect.isclass(obj) and inspect.isfunction(inspect.unwrap(obj)) and \
                _defined_here(mod, name, obj):
            functions.append((name, obj))
    if consts:
        parts += ["## Constants", "", "| name | value |", "| --- | --- |"]
        parts += [f"| `{n}` | `{_constant_text(v).replace('|', chr(92) + '|')}` |" for n, v in consts]
        parts.append("")
    if classes:
        parts += ["## Classes", ""] + [render_class(n, c, out_dir) for n, c in classes]
    if functions:
        parts += ["## Functions", ""] + [render_function(n, f, out_dir) for n, f in functions]
    if not (consts or classes or functions):
        parts.append("*(no public members)*\n")
    return "\n".join(parts).rstrip() + "\n", summary


def module_names() -> list[str]:
    pkg = importlib.import_module(PACKAGE)
    names = [PACKAGE] + [m.name for m in pkgutil.walk_packages(pkg.__path__, PACKAGE + ".")]
    return sorted(n for n in names if not any(part.startswith("_") for part in n.split(".")[1:]))


def build(out_dir: Path) -> dict[str, str]:
    """{file name: text} of every page and the index."""
    pages, summaries = {}, {}
    for modname in module_names():
        text, summary = render_module(modname, out_dir)
        pages[page_name(modname) + ".md"] = text
        summaries[modname] = summary
    index = ["# API reference", "",
             f"Generated from the docstrings by `docs/make_api.py` (`python docs/make_api.py` rewrites "
             f"these pages; `--check` tells whether they are current). Shapes follow the jaxtyping notation of "
             f"`dreamsteer_jax/types.py`; interfaces between modules are fixed in [contracts](../contracts.md).", "",
             "| module | summary |", "| --- | --- |"]
    for modname, summary in summaries.items():
        index.append(f"| [`{modname}`]({page_name(modname)}.md) | {_escape(summary).replace('|', chr(92) + '|')} |")
    pages["index.md"] = "\n".join(index) + "\n"
    return pages


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    ap.add_argument("--check", action="store_true", help="compare with the pages in --out, write nothing")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    pages = build(args.out)
    if args.check:
        stale = [n for n, t in pages.items() if not (args.out / n).exists() or (args.out / n).read_text() != t]
        extra = sorted(p.name for p in args.out.glob("*.md") if p.name not in pages) if args.out.exists() else []
        if stale or extra:
            print(f"API pages out of date: {stale + extra}; run python docs/make_api.py")
            return 1
        print(f"{len(pages)} API pages up to date")
        return 0
    args.out.mkdir(parents=True, exist_ok=True)
    for old in args.out.glob("*.md"):
        if old.name not in pages:
            old.unlink()
    for name, text in pages.items():
        (args.out / name).write_text(text)
    print(f"wrote {len(pages)} pages to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
