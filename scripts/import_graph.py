#!/usr/bin/env python
"""The package's import graph: each module's lfa_jax imports, any cycle, layer violations, and private names
used across modules.

  python scripts/import_graph.py [ROOT]

ROOT (default: this checkout) holds the `lfa_jax` package. Every import counts, also those
inside functions (a function-local import that hides a cycle is still a cycle) and
`importlib.import_module("lfa_jax....")` calls: an f-string such as f"lfa_jax.agents.{algo}"
is an import of every module under its constant prefix. A layer violation is an import against
the direction of `LAYERS`: from `lfa_jax.run` (the loop, evaluation, layout: algorithm-agnostic)
of `lfa_jax.agents` (the algorithms, which build on `lfa_jax.run`; the entry points pass them
in); from the algorithms of `lfa_jax.analysis` (which analyses trained agents); and from the
pieces the algorithms share (`lfa_jax.nets`, `lfa_jax.rl`, `lfa_jax.envs`) of the algorithms,
the loop or the analysis. Exit status 1 when there is a cycle, a layer violation or a
cross-module private name.
"""

import ast
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parent.parent
# (lower layer, higher layer): no module of the first may import one of the second.
_SHARED = ("lfa_jax.nets", "lfa_jax.rl", "lfa_jax.envs")
LAYERS = (("lfa_jax.run", "lfa_jax.agents"), ("lfa_jax.agents", "lfa_jax.analysis"),
          *((low, high) for low in _SHARED for high in ("lfa_jax.agents", "lfa_jax.run", "lfa_jax.analysis")),
          ("lfa_jax.nets", "lfa_jax.rl"), ("lfa_jax.nets", "lfa_jax.envs"), ("lfa_jax.envs", "lfa_jax.nets"),
          ("lfa_jax.envs", "lfa_jax.rl"))


def module_name(path: pathlib.Path, root: pathlib.Path) -> str:
  parts = path.relative_to(root).with_suffix("").parts
  return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def within(name: str, package: str) -> bool:
  return name == package or name.startswith(package + ".")


def importlib_targets(node: ast.AST, modules: set) -> set:
  """The lfa_jax modules an `importlib.import_module(...)` call (`node`) can load; empty for any other node.

  A constant name gives its module; an f-string gives every module under its constant prefix
  (f"lfa_jax.agents.{algo}": each module of lfa_jax.agents).
  """
  if not isinstance(node, ast.Call) or not node.args:
    return set()
  func = node.func
  name = func.attr if isinstance(func, ast.Attribute) else func.id if isinstance(func, ast.Name) else None
  if name != "import_module":
    return set()
  arg = node.args[0]
  if isinstance(arg, ast.Constant) and isinstance(arg.value, str) and arg.value.startswith("lfa_jax"):
    return {resolve(arg.value, modules)}
  if isinstance(arg, ast.JoinedStr):
    prefix = ""
    for part in arg.values:
      if not (isinstance(part, ast.Constant) and isinstance(part.value, str)):
        break
      prefix += part.value
    if prefix.startswith("lfa_jax"):
      return {m for m in modules if m.startswith(prefix) and m != prefix.rstrip(".")}
  return set()


def resolve(name: str, modules: set) -> str:
  """The module `name` refers to: itself, or its package when it names a member."""
  while name and name not in modules:
    name = name.rpartition(".")[0]
  return name


def main(root: pathlib.Path = ROOT) -> int:
  files = sorted((root / "lfa_jax").rglob("*.py"))
  modules = {module_name(f, root) for f in files}
  graph, private = {}, []
  for f in files:
    me = module_name(f, root)
    deps = set()
    tree = ast.parse(f.read_text())
    aliases = set()  # names bound to lfa_jax modules in this file
    for node in ast.walk(tree):
      if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("lfa_jax"):
        aliases.update(a.asname or a.name for a in node.names if f"{node.module}.{a.name}" in modules)
      elif isinstance(node, ast.Import):
        aliases.update(a.asname or a.name for a in node.names if a.name.startswith("lfa_jax"))
    for node in ast.walk(tree):
      if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("lfa_jax"):
        for alias in node.names:
          full = f"{node.module}.{alias.name}"
          target = full if full in modules else resolve(node.module, modules)
          if alias.name.startswith("_") and target != me:
            private.append(f"{me}: from {node.module} import {alias.name}")
          deps.add(target)
      elif isinstance(node, ast.Import):
        deps.update(resolve(a.name, modules) for a in node.names if a.name.startswith("lfa_jax"))
      elif isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__"):
        if isinstance(node.value, ast.Name) and node.value.id in aliases:
          private.append(f"{me}: {node.value.id}.{node.attr}")
      deps.update(importlib_targets(node, modules))
    deps.discard(me)
    deps.discard("lfa_jax")
    graph[me] = sorted(d for d in deps if d)
  # cycles: a depth-first search over the graph
  cycles, state = [], {}

  def visit(m, stack):
    state[m] = 1
    for d in graph.get(m, []):
      if state.get(d) == 1:
        cycles.append(stack[stack.index(d):] + [d] if d in stack else [m, d])
      elif not state.get(d):
        visit(d, stack + [d])
    state[m] = 2

  for m in sorted(graph):
    if not state.get(m):
      visit(m, [m])
  layers = [f"{m} -> {d} ({low} must not import {high})" for low, high in LAYERS
            for m in sorted(graph) if within(m, low) for d in graph[m] if within(d, high)]
  for m in sorted(graph):
    print(f"{m}: {', '.join(graph[m]) or '-'}")
  print(f"\n{len(graph)} modules; cycles: {len(cycles)}; cross-module private names: {len(private)}; "
        f"layer violations: {len(layers)}")
  for c in cycles:
    print("cycle:", " -> ".join(c))
  for p in private:
    print("private:", p)
  for v in layers:
    print("layer:", v)
  return 1 if cycles or private or layers else 0


if __name__ == "__main__":
  if len(sys.argv) > 2:
    sys.exit("usage: python scripts/import_graph.py [ROOT] (ROOT: the folder holding the lfa_jax package)")
  sys.exit(main(pathlib.Path(sys.argv[1]).resolve() if len(sys.argv) == 2 else ROOT))
