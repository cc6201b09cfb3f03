"""The API reference, one page per package, generated from each package's ``__all__``.

Nothing here lists a name: at every build this extension imports ``torchrl_cady``, each of its
public subpackages and each public module that exports more than its package (a task's module), and writes ``api/<package>.rst`` (not committed) with an autodoc entry for every
name in that package's ``__all__``, then the docstrings of the package's modules. A name a package re-exports from a deeper one (the top-level
``torchrl_cady.CADYWorldModel`` is ``torchrl_cady.world_models.CADYWorldModel``) is documented once,
in its home package, the deepest package whose ``__all__`` holds the same object; the re-exporting
page lists it in a summary table, and the object inventory gets its re-exported name as an alias
of the home entry, so ``:class:`torchrl_cady.CADYWorldModel``` resolves here and in other projects'
intersphinx. A name in ``__all__`` that the package does not define stops the build.

The hooks below correct what autodoc would otherwise show for this code base: names in a module's
docstring, arguments documented together (``obs, action: ...``), constants' ``#:`` comments in
submodules, class argument types under postponed annotations, and the abstract ``_refit`` a planner
subclass writes. Each says why.
"""
from __future__ import annotations

import importlib
import inspect
import pkgutil
import re
import sys
from pathlib import Path

from sphinx.application import Sphinx
from sphinx.domains.python import ObjectEntry
from sphinx.errors import ExtensionError
from sphinx.pycode import ModuleAnalyzer
from sphinx.util.inspect import signature as sphinx_signature
from sphinx.util.inspect import stringify_signature
from sphinx.util.typing import stringify_annotation

# A constant whose repr is longer than this is shown without its value (a preset table).
MAX_VALUE_CHARS = 200


def public_packages(root: str) -> list[str]:
    """``root``, every public subpackage below it, and every public module whose ``__all__`` holds a
    name its package does not export (a task module's constants and functions), sorted."""
    package = importlib.import_module(root)
    names = [root]
    for info in pkgutil.walk_packages(package.__path__, prefix=root + "."):
        if any(part.startswith("_") for part in info.name.split(".")):
            continue
        if info.ispkg or _exports_more_than_its_package(info.name):
            names.append(info.name)
    return sorted(names)


def _exports_more_than_its_package(name: str) -> bool:
    module = importlib.import_module(name)
    parent = importlib.import_module(name.rpartition(".")[0])
    shared = getattr(parent, "__all__", ())
    return any(n not in shared or getattr(parent, n, None) is not getattr(module, n) for n in getattr(module, "__all__", ()))


def exported(root: str) -> dict[str, list[tuple[str, object, str]]]:
    """``{package: [(name, object, home package), ...]}`` in ``__all__`` order."""
    modules = {name: importlib.import_module(name) for name in public_packages(root)}
    table = {}
    for package, module in modules.items():
        names = getattr(module, "__all__", None)
        if names is None:
            raise ExtensionError(f"{package} has no __all__: the API reference is generated from it, so define one")
        rows = []
        for name in names:
            if not hasattr(module, name):
                raise ExtensionError(f"{package}.__all__ lists {name!r}, which {package} does not define")
            obj = getattr(module, name)
            homes = [p for p, m in modules.items() if name in getattr(m, "__all__", ()) and getattr(m, name, None) is obj]
            owner = getattr(obj, "__module__", None) or ""
            # deepest first; between equals, the package the object is defined in, then by name
            home = min(homes, key=lambda p: (-p.count("."), not owner.startswith(p + "."), p))
            rows.append((name, obj, home))
        table[package] = rows
    return table


def _entry(package: str, name: str, obj) -> list[str]:
    full = f"{package}.{name}"
    if inspect.isclass(obj):
        # Inherited members are shown when a class of this library defines them (CEMPlanner.plan
        # comes from MPCPlanner), not when torch or torchrl does (nn.Module's hundred methods).
        root = package.split(".")[0]
        bases = obj.__mro__[1:]
        foreign = [b for b in bases if (b.__module__ or "").split(".")[0] != root]
        lines = [f".. autoclass:: {full}", "   :members:", "   :undoc-members:", "   :show-inheritance:"]
        if foreign:
            lines.append(f"   :inherited-members: {', '.join(sorted({b.__name__ for b in foreign}))}")
            # annotation-only attributes of a foreign base (nn.Module's ``training: bool``) slip past
            # that filter: leave out those that no class of ours declares
            ours = {n for b in obj.__mro__ if b not in foreign for n in [*vars(b), *vars(b).get("__annotations__", {})]}
            theirs = {n for b in foreign for n in vars(b).get("__annotations__", {}) if not n.startswith("_")}
            if theirs - ours:
                lines.append(f"   :exclude-members: {', '.join(sorted(theirs - ours))}")
        return [*lines, ""]
    if inspect.isroutine(obj):
        return [f".. autofunction:: {full}", ""]
    lines = [f".. autodata:: {full}"]
    if len(repr(obj)) > MAX_VALUE_CHARS:
        lines.append("   :no-value:")
    return [*lines, ""]


def page(package: str, rows: list[tuple[str, object, str]]) -> str:
    own = [(n, o) for n, o, home in rows if home == package]
    reexported = [(n, home) for n, _, home in rows if home != package]
    lines = [package, "=" * len(package), "", f".. automodule:: {package}", "", f".. currentmodule:: {package}", ""]
    if own:
        lines += [".. autosummary::", "   :nosignatures:", ""] + [f"   {n}" for n, _ in own] + [""]
    if reexported:
        # the table names full paths, which autosummary wants outside the current module
        lines += ["Re-exported here", "-" * 16, "",
                  f"``from {package} import NAME`` also gives these names, documented in their own package:", "",
                  ".. currentmodule:: None", "", ".. autosummary::", "   :nosignatures:", ""]
        lines += [f"   ~{home}.{n}" for n, home in reexported] + ["", f".. currentmodule:: {package}", ""]
    if own:
        lines += ["Reference", "-" * 9, ""]
        for name, obj in own:
            lines += _entry(package, name, obj)
    modules = _modules(package)
    if modules:
        # the modules' headers (conventions said once, what lives where); their names are
        # documented above, under the package
        lines += ["Modules", "-" * 7, ""]
        for module in modules:
            lines += [module, "~" * len(module), "", f".. automodule:: {module}", ""]
    return "\n".join(lines)


def _modules(package: str) -> list[str]:
    """The public modules (not packages) of ``package`` that have a docstring and no page of their own."""
    path = getattr(importlib.import_module(package), "__path__", None)
    if path is None:  # a module with a page of its own
        return []
    found = []
    for info in pkgutil.iter_modules(path, prefix=package + "."):
        if not info.ispkg and not info.name.rpartition(".")[2].startswith("_"):
            if importlib.import_module(info.name).__doc__ and not _exports_more_than_its_package(info.name):
                found.append(info.name)
    return found


def write_pages(app: Sphinx) -> None:
    out = Path(app.srcdir) / app.config.cady_api_dir
    out.mkdir(exist_ok=True)
    table = exported(app.config.cady_api_root)
    app.cady_api_aliases = [(p, n, home) for p, rows in table.items() for n, _, home in rows if home != p]
    app.cady_api_homes = {id(obj): f"{home}.{n}" for rows in table.values() for n, obj, home in rows}
    wanted = {f"{package}.rst": page(package, rows) for package, rows in table.items()}
    for stale in set(p.name for p in out.glob("*.rst")) - set(wanted):
        (out / stale).unlink()  # a package that is gone
    for filename, text in wanted.items():
        path = out / filename
        if not path.exists() or path.read_text() != text:  # unchanged pages stay unchanged for Sphinx
            path.write_text(text)


def add_aliases(app: Sphinx, env) -> None:
    domain = env.get_domain("py")
    for package, name, home in getattr(app, "cady_api_aliases", []):
        target = domain.objects.get(f"{home}.{name}")
        if target is not None:  # a missing home entry fails the build on its own
            domain.objects[f"{package}.{name}"] = ObjectEntry(target.docname, target.node_id, target.objtype, True)


def resolve_in_module(app: Sphinx, env, node, contnode):
    """A name in a module's docstring means what it means in that module's code.

    ``:class:`GaussianWorldModel``` in the docstring of ``torchrl_cady.world_models.cady`` names the
    class that module imports, documented as ``torchrl_cady.world_models.GaussianWorldModel``;
    Sphinx looks only for ``torchrl_cady.world_models.cady.GaussianWorldModel``. When the first part of an
    unresolved target is a name of the module the reference sits in, and that object is
    documented under the same name, the reference goes there; any other stays unresolved.
    """
    modname, target = node.get("py:module"), node.get("reftarget", "")
    if node.get("refdomain") != "py" or not modname or modname not in sys.modules:
        return None
    first, _, rest = target.lstrip(".").partition(".")
    obj = getattr(sys.modules[modname], first, None)
    home = getattr(app, "cady_api_homes", {}).get(id(obj)) if obj is not None else None
    if home is None or home.rpartition(".")[2] != first:
        return None
    full = f"{home}.{rest}" if rest else home
    return env.get_domain("py").resolve_xref(env, node["refdoc"], app.builder, node["reftype"], full, node, contnode)


_SHARED_FIELD = re.compile(r"^(\s*):(param|keyword) ((?:[\w\\*]+, )+[\w\\*]+):(.*)$")


def split_shared_fields(app, what, name, obj, options, lines: list[str]) -> None:
    """``obs, action: inputs ...`` documents two arguments at once: give each its own field.

    Napoleon keeps such an entry as ``:param obs, action:``, which Sphinx reads as the type
    ``obs,`` of an argument ``action``. Each name gets the shared description (and, through
    ``autodoc_typehints``, its own type).
    """
    out, i = [], 0
    while i < len(lines):
        match = _SHARED_FIELD.match(lines[i])
        if not match:
            out.append(lines[i])
            i += 1
            continue
        indent, kind, names, first = match.groups()
        body, i = [], i + 1
        while i < len(lines) and lines[i].strip() and lines[i].startswith(indent + " "):  # its continuation lines
            body.append(lines[i])
            i += 1
        for field in names.split(", "):
            out += [f"{indent}:{kind} {field}:{first}", *body]
    lines[:] = out


def drop_type_docstrings(app, what, name, obj, options, lines: list[str]) -> None:
    """A constant without a doc comment would show its type's docstring (``dict``'s): drop it."""
    own = [line for line in lines if line.strip()]
    if what == "data" and own == [line for line in inspect.cleandoc(type(obj).__doc__ or "").splitlines() if line.strip()]:
        lines.clear()


def doc_comments(app, what, name, obj, options, lines: list[str]) -> None:
    """A constant's docstring is its ``#:`` comment in the module that defines it.

    autodoc looks for ``#:`` comments only in the module it documents (``torchrl_cady.world_models``),
    not in the submodule the constant comes from (``world_models/cady.py``). Runs after napoleon,
    which would read ``Joint torques, in order: ...`` as a type and a description.
    """
    if what != "data":
        return
    package, _, short = name.rpartition(".")
    for modname, module in sorted(sys.modules.items()):
        # the package's own modules, and the module itself where it has a page (napoleon has read
        # its comment as a type there: the raw comment replaces it)
        inside = modname == package or modname.startswith(package + ".")
        if inside and module is not None and getattr(module, short, None) is obj:
            comment = ModuleAnalyzer.for_module(modname).find_attr_docs().get(("", short))
            if comment:
                lines[:] = list(comment)
                return


def init_typehints(app, what, name, obj, options, signature, return_annotation):
    """A class's ``Args`` get the types of its ``__init__``, evaluated, and its signature.

    With ``autodoc_typehints = "description"`` Sphinx 9 records a class's parameter types from the
    class object, where postponed annotations (``from __future__ import annotations``) stay
    strings such as ``"nn.Module"`` that resolve nowhere; the ``__init__`` function evaluates them
    in its module. Runs after Sphinx's own recording and overwrites it.
    """
    init = getattr(obj, "__init__", None)
    if what != "class" or init is None or init is object.__init__:
        return
    try:
        sig = sphinx_signature(init, bound_method=True, type_aliases=app.config.autodoc_type_aliases)
    except (TypeError, ValueError):
        return
    mode = "smart" if app.config.autodoc_typehints_format == "short" else "fully-qualified"
    recorded = app.env.current_document.autodoc_annotations.setdefault(name, {})
    for param in sig.parameters.values():
        if param.annotation is not param.empty:
            recorded[param.name] = stringify_annotation(param.annotation, mode)
    if signature == "(*args, **kwargs)":
        # tensordict's and torchrl's base classes define __new__(cls, *args, **kwargs), which autodoc
        # prefers to __init__: show the arguments the class actually takes
        return stringify_signature(sig, show_annotation=False, show_return_annotation=False), None
    return None


def keep_abstract_private(app, what, name, obj, skip, options):
    """An abstract ``_method`` is what a subclass must write (``MPCPlanner._refit``): document it."""
    if what == "class" and name.startswith("_") and not name.startswith("__") and getattr(obj, "__isabstractmethod__", False):
        return False
    return None


def setup(app: Sphinx) -> dict:
    app.add_config_value("cady_api_root", "torchrl_cady", "env")
    app.add_config_value("cady_api_dir", "api", "env")
    app.connect("builder-inited", write_pages)
    app.connect("env-updated", add_aliases)
    app.connect("missing-reference", resolve_in_module)
    app.connect("autodoc-process-docstring", drop_type_docstrings, priority=400)  # before napoleon (500)
    app.connect("autodoc-process-docstring", doc_comments, priority=600)
    app.connect("autodoc-process-signature", init_typehints, priority=600)  # after Sphinx records hints (500)
    app.connect("autodoc-process-docstring", split_shared_fields, priority=600)  # after napoleon (500)
    app.connect("autodoc-skip-member", keep_abstract_private)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
