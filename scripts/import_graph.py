#!/usr/bin/env python
"""The package's import graph: each module's lfa_jax imports, any cycle, and private names used across modules.

  python scripts/import_graph.py

Every import counts, also those inside functions (a function-local import that hides a
cycle is still a cycle). Exit status 1 when there is a cycle or a cross-module private name.
"""

import ast
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parent.parent
PKG = ROOT / "lfa_jax"


def module_name(path: pathlib.Path) -> str:
  parts = path.relative_to(ROOT).with_suffix("").parts
  return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def resolve(name: str, modules: set) -> str:
  """The module `name` refers to: itself, or its package when it names a member."""
  while name and name not in modules:
    name = name.rpartition(".")[0]
  return name


def main() -> int:
  files = sorted(PKG.rglob("*.py"))
  modules = {module_name(f) for f in files}
  graph, private = {}, []
  for f in files:
    me = module_name(f)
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
  for m in sorted(graph):
    print(f"{m}: {', '.join(graph[m]) or '-'}")
  print(f"\n{len(graph)} modules; cycles: {len(cycles)}; cross-module private names: {len(private)}")
  for c in cycles:
    print("cycle:", " -> ".join(c))
  for p in private:
    print("private:", p)
  return 1 if cycles or private else 0


if __name__ == "__main__":
  sys.exit(main())
