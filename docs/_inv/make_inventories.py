"""Write the intersphinx inventories of torch, tensordict and torchrl that the docs build reads.

    python docs/_inv/make_inventories.py     # rewrites docs/_inv/{torch,tensordict,torchrl}.inv

Why: the docs build never touches the network (CI and the developers' machines reach no
documentation site), yet our pages and signatures should link ``torch.Tensor``,
``tensordict.TensorDictBase`` or ``torchrl.envs.EnvBase`` to those projects' own docs. So the
inventories are committed, and since their ``objects.inv`` cannot be downloaded here, this script
rebuilds equivalent ones from the installed packages (the versions pinned in constraints.txt).
Rerun it after a version bump of one of the three and commit the result.

How: it imports each project's public modules (the list in ``PROJECTS``), takes their public
names (``__all__`` where a module has one, else ``dir()`` without ``_`` names), keeps the objects
the project itself defines, and writes one entry per name with the URI the project's site uses
for it (checked against the sites in December 2026):

- torch: ``https://docs.pytorch.org/docs/stable/generated/<name>.html#<name>`` for classes and
  functions; ``torch.Tensor`` on ``tensors.html`` (its methods on their own generated pages),
  ``torch.dtype`` / ``device`` / ``layout`` / ``memory_format`` on ``tensor_attributes.html``,
  ``torch.Size`` on ``size.html``, ``torch.distributions`` and ``torch.utils.data`` on their single
  pages ``distributions.html`` (anchored by the defining module: ``torch.distributions.normal.Normal``)
  and ``data.html``; a module on ``<module without torch.>.html``.
- tensordict: ``https://docs.pytorch.org/tensordict/stable/reference/generated/<name>.html#<name>``.
- torchrl: ``https://docs.pytorch.org/rl/stable/reference/generated/<name>.html#<name>``.

An object reached under several names (``torch.nn.Linear`` is also
``torch.nn.modules.linear.Linear``) gets one page, the first name met in the module order of
``PROJECTS``, and every other name, its defining ``__module__.__qualname__`` included, as an entry
pointing at that page: autodoc writes annotations by the defining module, and a site built with
Sphinx >= 4 lists that ``:canonical:`` name too. A class's public methods and attributes point at
anchors of its page (torch's Tensor methods at their own pages). The format is Sphinx's inventory
version 2, read back by ``sphinx.util.inventory.InventoryFile``; the output is deterministic
(sorted), so a rerun with the same versions changes no byte.
"""
from __future__ import annotations

import importlib
import inspect
import sys
import warnings
import zlib
from pathlib import Path

HERE = Path(__file__).resolve().parent

PROJECTS = {
    "torch": {
        "base": "https://docs.pytorch.org/docs/stable/",
        "modules": [
            "torch", "torch.nn", "torch.nn.functional", "torch.nn.init", "torch.nn.utils", "torch.optim",
            "torch.optim.lr_scheduler", "torch.distributions", "torch.func", "torch.autograd", "torch.utils.data",
            "torch.linalg", "torch.special", "torch.fft", "torch.random", "torch.testing",
        ],
    },
    "tensordict": {
        "base": "https://docs.pytorch.org/tensordict/stable/",
        "modules": ["tensordict", "tensordict.nn", "tensordict.nn.distributions", "tensordict.utils"],
    },
    "torchrl": {
        "base": "https://docs.pytorch.org/rl/stable/",
        # transforms first: the site documents them under torchrl.envs.transforms
        "modules": [
            "torchrl.envs.transforms", "torchrl.envs", "torchrl.envs.utils", "torchrl.envs.libs.gym", "torchrl.data",
            "torchrl.modules", "torchrl.objectives", "torchrl.collectors", "torchrl.record", "torchrl.record.loggers",
            "torchrl.trainers",
        ],
    },
}

# torch's pages that hold several objects instead of one generated page each
_TORCH_PAGES = {
    "torch.Tensor": "tensors.html", "torch.dtype": "tensor_attributes.html", "torch.device": "tensor_attributes.html",
    "torch.layout": "tensor_attributes.html", "torch.memory_format": "tensor_attributes.html", "torch.Size": "size.html",
}
_TORCH_MODULE_PAGES = {"torch": "torch.html", "torch.utils.data": "data.html", "torch.distributions": "distributions.html"}


def _public_names(module) -> list[str]:
    names = getattr(module, "__all__", None)
    if names is None:
        names = [n for n in dir(module) if not n.startswith("_")]
    return sorted(set(names))


def _objtype(obj) -> str | None:
    if inspect.ismodule(obj):
        return "module"
    if inspect.isclass(obj):
        return "exception" if issubclass(obj, BaseException) else "class"
    if inspect.isroutine(obj) or callable(obj):
        return "function"
    return None


def _member_type(cls, name: str) -> str | None:
    raw = inspect.getattr_static(cls, name, None)
    if isinstance(raw, (staticmethod, classmethod)) or inspect.isroutine(raw):
        return "method"
    if isinstance(raw, property) or inspect.isdatadescriptor(raw) or inspect.ismemberdescriptor(raw):
        return "attribute"
    return None


def _page(project: str, name: str, objtype: str) -> str:
    """The URI (relative to the site's base) of the page documenting ``name``."""
    if project == "torch":
        if objtype == "module":
            return _TORCH_MODULE_PAGES.get(name, name.removeprefix("torch.") + ".html") + f"#module-{name}"
        if name in _TORCH_PAGES:
            return f"{_TORCH_PAGES[name]}#{name}"
        for prefix, page in (("torch.distributions.", "distributions.html"), ("torch.utils.data.", "data.html")):
            if name.startswith(prefix):
                return f"{page}#{name}"
        return f"generated/{name}.html#{name}"
    if objtype == "module":
        section = name.split(".")[1] if "." in name else name
        return f"reference/{section}.html#module-{name}"
    return f"reference/generated/{name}.html#{name}"


def collect(project: str) -> dict[str, tuple[str, str]]:
    """``{name: (objtype, uri)}`` for every public name of ``project``'s listed modules."""
    spec = PROJECTS[project]
    entries: dict[str, tuple[str, str]] = {}
    homes: dict[int, tuple[str, str]] = {}  # id(obj) -> (documented name, uri of its page)

    def add(name: str, objtype: str, uri: str) -> None:
        entries.setdefault(name, (objtype, uri))

    for modname in spec["modules"]:
        module = importlib.import_module(modname)
        add(modname, "module", _page(project, modname, "module"))
        for short in _public_names(module):
            try:
                obj = getattr(module, short)
            except AttributeError:
                continue  # an __all__ entry the module does not define
            objtype = _objtype(obj)
            owner = getattr(obj, "__module__", None) or ""
            if objtype in (None, "module") or not (owner == project or owner.startswith(project + ".")):
                continue
            name = f"{modname}.{short}"
            if id(obj) in homes:  # a second name of an object already documented
                add(name, objtype, homes[id(obj)][1])
                continue
            canonical = f"{owner}.{getattr(obj, '__qualname__', short)}"
            # the distributions page documents each class under its defining module
            uri = _page(project, canonical if modname == "torch.distributions" else name, objtype)
            homes[id(obj)] = (name, uri)
            add(name, objtype, uri)
            if canonical != name and "<" not in canonical:
                add(canonical, objtype, uri)
            if objtype in ("class", "exception"):
                page = uri.split("#")[0]
                # torch.Tensor's methods live on its C base class; elsewhere only what the class defines
                for member in sorted(dir(obj) if name == "torch.Tensor" else vars(obj)):
                    if member.startswith("_"):
                        continue
                    mtype = _member_type(obj, member)
                    if mtype is None:
                        continue
                    if name == "torch.Tensor" and mtype == "method":
                        member_uri = _page(project, f"{name}.{member}", "function")
                    else:
                        member_uri = f"{page}#{name}.{member}"
                    for prefix in {name, canonical}:
                        add(f"{prefix}.{member}", mtype, member_uri)
    return entries


def write(project: str, version: str, entries: dict[str, tuple[str, str]], path: Path) -> None:
    header = (
        "# Sphinx inventory version 2\n"
        f"# Project: {project}\n"
        f"# Version: {version}\n"
        "# The remainder of this file is compressed using zlib.\n"
    )
    body = "".join(f"{name} py:{objtype} 1 {uri} -\n" for name, (objtype, uri) in sorted(entries.items()))
    path.write_bytes(header.encode() + zlib.compress(body.encode(), 9))


def main() -> None:
    warnings.simplefilter("ignore")  # deprecation warnings of the walked modules are not ours
    for project in PROJECTS:
        version = importlib.import_module(project).__version__.split("+")[0]
        entries = collect(project)
        path = HERE / f"{project}.inv"
        write(project, version, entries, path)
        print(f"{path.name}: {len(entries)} entries ({project} {version})", file=sys.stderr)


if __name__ == "__main__":
    main()
