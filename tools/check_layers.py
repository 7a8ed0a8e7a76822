"""Checks that fisjax's modules import only downward and that no import cycle joins them.

    python tools/check_layers.py            # the checkout's fisjax/; exit 1 and a list on failure
    python tools/check_layers.py --root DIR # the fisjax/ package under DIR

Every module under ``fisjax/`` is parsed with :mod:`ast` (nothing is imported or run), and
every import statement in it is read: at module level, inside functions and under
``if TYPE_CHECKING``. ``from fisjax.sim import env`` is an import of the submodule
``fisjax.sim.env`` when that module exists, and of the package ``fisjax.sim`` (its
``__init__.py``) otherwise. Each module belongs to one layer of :data:`LAYERS` (low -> high),
and a module may import only

* modules of a lower layer, or
* modules of its own layer's group (the layer-0 core is one group; in layer 1 ``models``,
  ``data`` and ``sim`` are three, which import none of each other),

with no cycle among the imports (a cycle within a group fails too), and none of the few
downward imports that :data:`FORBIDDEN` refuses (``eval`` -> ``training``). The package root
``fisjax/__init__.py`` is the one exception: any module may ``import fisjax`` (the bootstrap that
sets the XLA flags before JAX starts, docs/design.md), because the root's module-level imports
must themselves be core; the root's function-level (lazy, re-exporting) imports may reach any
layer, and ``import fisjax`` closes no cycle. A module in no layer of the table is an error, so
that a new subpackage gets a place.

Each failure prints as ``file:line: importer (layer) -> imported (layer)``; a cycle prints its
modules and the import line of each of its edges.
"""

from __future__ import annotations

import argparse
import ast
import os
import sys
from collections.abc import Iterator
from typing import NamedTuple

PACKAGE = "fisjax"

#: The layers, low -> high: (layer name, its groups, each group's module prefixes). A module
#: belongs to the group of the longest prefix it equals or lies under (``fisjax.sim`` holds
#: ``fisjax.sim.env``). Modules of one group may import each other; groups of one layer may not.
LAYERS: tuple[tuple[str, tuple[tuple[str, ...], ...]], ...] = (
    ("core", (("fisjax._xla_flags", "fisjax.utils", "fisjax.config", "fisjax.geometry",
               "fisjax.actions", "fisjax.tokenizers", "fisjax.diffusion",
               "fisjax.compile_cache", "fisjax.spec", "fisjax.protocol"),)),
    ("models/data/sim", (("fisjax.models",), ("fisjax.data",), ("fisjax.sim",))),
    ("losses/sampling", (("fisjax.losses", "fisjax.sampling"),)),
    ("weights", (("fisjax.weights",),)),
    ("training", (("fisjax.training",),)),
    ("inference", (("fisjax.inference",),)),
    ("eval", (("fisjax.eval",),)),
    ("datagen", (("fisjax.datagen",),)),
    ("serve", (("fisjax.serve",),)),
)

#: Downward imports that are refused all the same: (importer prefix, imported prefix, why).
FORBIDDEN: tuple[tuple[str, str, str], ...] = (
    ("fisjax.eval", "fisjax.training",
     "eval loads a run through fisjax.inference.load_policy and turns the compilation cache on "
     "through fisjax.compile_cache"),
)


class Place(NamedTuple):
  layer: int  # index into LAYERS; len(LAYERS) for the package root
  group: str  # the group's first prefix: what an error names


class Import(NamedTuple):
  importer: str
  imported: str
  path: str  # the importer's file, relative to the root
  line: int
  top_level: bool  # at module level (not inside a function or class body's method)


def place(module: str) -> Place | None:
  """The layer and group of ``module`` (a dotted name), None when :data:`LAYERS` has none."""
  if module == PACKAGE:
    return Place(len(LAYERS), PACKAGE)
  best = None
  for layer, (_, groups) in enumerate(LAYERS):
    for group in groups:
      for prefix in group:
        if _under(module, prefix):
          if best is None or len(prefix) > best[0]:
            best = (len(prefix), Place(layer, group[0]))
  return None if best is None else best[1]


def _under(module: str, prefix: str) -> bool:
  return module == prefix or module.startswith(prefix + ".")


def layer_name(p: Place) -> str:
  return "root" if p.layer == len(LAYERS) else f"{p.layer} {LAYERS[p.layer][0]}"


def find_modules(root: str) -> dict[str, str]:
  """``{dotted module name: file path}`` of every ``.py`` file under ``<root>/fisjax``."""
  base = os.path.join(root, PACKAGE)
  if not os.path.isfile(os.path.join(base, "__init__.py")):
    raise FileNotFoundError(f"root: expected a {PACKAGE}/__init__.py under {root!r}, found none")
  modules = {}
  for directory, dirs, files in os.walk(base):
    dirs[:] = sorted(d for d in dirs if d != "__pycache__" and not d.startswith("."))
    for name in sorted(files):
      if name.endswith(".py"):
        path = os.path.join(directory, name)
        parts = os.path.relpath(path, root)[:-3].split(os.sep)
        if parts[-1] == "__init__":
          parts = parts[:-1]
        modules[".".join(parts)] = path
  return modules


def _walk(tree: ast.AST) -> Iterator[tuple[ast.AST, bool]]:
  """Every node of ``tree`` with whether it is outside any function body."""
  stack = [(tree, True)]
  while stack:
    node, top = stack.pop()
    yield node, top
    inner = top and not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
    stack.extend((child, inner) for child in ast.iter_child_nodes(node))


def imports_of(module: str, path: str, modules: dict[str, str], root: str) -> list[Import]:
  """The imports of fisjax modules in ``module``'s source, each resolved to a module of
  ``modules`` (the longest existing prefix of the name)."""
  with open(path, encoding="utf-8") as f:
    tree = ast.parse(f.read(), filename=path)
  is_package = os.path.basename(path) == "__init__.py"
  rel = os.path.relpath(path, root)
  out = []

  def resolve(name: str) -> str | None:
    while name and name not in modules:
      name = name.rpartition(".")[0]
    return name or None

  for node, top in _walk(tree):
    targets = []
    if isinstance(node, ast.Import):
      targets = [alias.name for alias in node.names]
    elif isinstance(node, ast.ImportFrom):
      base = node.module or ""
      if node.level:  # relative: from the importer's package
        package = module if is_package else module.rpartition(".")[0]
        for _ in range(node.level - 1):
          package = package.rpartition(".")[0]
        base = f"{package}.{base}" if base else package
      # `from pkg import name`: the submodule pkg.name where it exists, else pkg itself.
      targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base
                 for a in node.names]
    for target in targets:
      if target != PACKAGE and not target.startswith(PACKAGE + "."):
        continue
      resolved = resolve(target)
      if resolved is not None and resolved != module:
        out.append(Import(module, resolved, rel, node.lineno, top))
  return out


def layer_errors(edges: list[Import]) -> list[str]:
  """An error line per import that goes up a layer, across groups of one layer, or into a module
  the table does not place."""
  errors = []
  for e in edges:
    a, b = place(e.importer), place(e.imported)
    where = f"{e.path}:{e.line}: {e.importer}"
    if a is None:
      errors.append(f"{where}: {e.importer} is in no layer of tools/check_layers.py's LAYERS")
      continue
    if b is None:
      errors.append(f"{where} -> {e.imported}: {e.imported} is in no layer of "
                    "tools/check_layers.py's LAYERS")
      continue
    if e.imported == PACKAGE:
      continue  # the bootstrap; the root's own module-level imports are checked to be core
    if e.importer == PACKAGE:
      if e.top_level and b.layer != 0:
        errors.append(f"{where} (root) -> {e.imported} ({layer_name(b)}): the package root "
                      "imports only core modules at module level (lazily, in a function, "
                      "anything)")
      continue
    if b.layer > a.layer:
      errors.append(f"{where} ({layer_name(a)}) -> {e.imported} ({layer_name(b)}): upward "
                    "import")
    elif b.layer == a.layer and b.group != a.group:
      errors.append(f"{where} ({layer_name(a)}, {a.group}) -> {e.imported} ({b.group}): "
                    "import between independent groups of one layer")
    for low, high, why in FORBIDDEN:
      if _under(e.importer, low) and _under(e.imported, high):
        errors.append(f"{where} -> {e.imported}: refused ({why})")
  return errors


def cycles(edges: list[Import]) -> list[list[str]]:
  """The strongly connected components of more than one module (Tarjan), each as a list of
  modules in a cycle's order where one exists through them all, else sorted."""
  graph: dict[str, set[str]] = {}
  for e in edges:
    graph.setdefault(e.importer, set()).add(e.imported)
    graph.setdefault(e.imported, set())
  index: dict[str, int] = {}
  low: dict[str, int] = {}
  on_stack: set[str] = set()
  stack: list[str] = []
  found = []
  counter = 0
  for start in sorted(graph):
    if start in index:
      continue
    # Iterative Tarjan: (node, iterator over its successors).
    work = [(start, iter(sorted(graph[start])))]
    index[start] = low[start] = counter
    counter += 1
    stack.append(start)
    on_stack.add(start)
    while work:
      node, succ = work[-1]
      for nxt in succ:
        if nxt not in index:
          index[nxt] = low[nxt] = counter
          counter += 1
          stack.append(nxt)
          on_stack.add(nxt)
          work.append((nxt, iter(sorted(graph[nxt]))))
          break
        if nxt in on_stack:
          low[node] = min(low[node], index[nxt])
      else:
        work.pop()
        if work:
          low[work[-1][0]] = min(low[work[-1][0]], low[node])
        if low[node] == index[node]:
          component = []
          while True:
            top = stack.pop()
            on_stack.discard(top)
            component.append(top)
            if top == node:
              break
          if len(component) > 1:
            found.append(sorted(component))
  return sorted(found)


def cycle_errors(edges: list[Import]) -> list[str]:
  errors = []
  for component in cycles(edges):
    members = set(component)
    lines = [f"{e.path}:{e.line}: {e.importer} -> {e.imported}" for e in edges
             if e.importer in members and e.imported in members]
    errors.append(f"import cycle among {', '.join(component)}:\n  " + "\n  ".join(lines))
  return errors


def check(root: str) -> tuple[list[str], list[Import]]:
  """``(errors, edges)`` of the package under ``root``."""
  modules = find_modules(root)
  edges = [e for m, p in modules.items() for e in imports_of(m, p, modules, root)]
  errors = [f"{os.path.relpath(p, root)}:1: {m} is in no layer of tools/check_layers.py's "
            "LAYERS" for m, p in modules.items() if place(m) is None]
  errors += layer_errors([e for e in edges if place(e.importer) is not None])
  # `import fisjax` (the bootstrap) is left out of the cycles: the root loads only core modules
  # (checked above), so it closes no cycle that loading runs through; its lazy re-exports would
  # otherwise join every module that bootstraps into one cycle.
  return errors + cycle_errors([e for e in edges if e.imported != PACKAGE]), edges


def main(argv=None) -> int:
  parser = argparse.ArgumentParser(prog="python tools/check_layers.py",
                                   description=__doc__.split("\n\n")[0])
  parser.add_argument("--root", default=os.path.dirname(os.path.dirname(os.path.abspath(
      __file__))), help=f"the directory that holds {PACKAGE}/ (default: this checkout)")
  parser.add_argument("--verbose", action="store_true",
                      help="also list the function-local imports of fisjax modules")
  args = parser.parse_args(argv)
  errors, edges = check(args.root)
  if args.verbose:
    local = [e for e in edges if not e.top_level]
    for e in local:
      print(f"{e.path}:{e.line}: function-local {e.importer} -> {e.imported}")
    print(f"{len(local)} function-local imports of fisjax modules")
  for line in errors:
    print(line)
  modules = len(find_modules(args.root))
  if errors:
    print(f"check_layers: {len(errors)} problem(s) in {len(edges)} imports", file=sys.stderr)
    return 1
  print(f"check_layers: {len(edges)} imports of {modules} modules go only downward, no cycles")
  return 0


if __name__ == "__main__":
  sys.exit(main())
