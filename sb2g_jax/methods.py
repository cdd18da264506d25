"""Methods as records, registered by name: the built-in four (DESIGN section 8) and users' own.

A ``Method`` is what an episode needs to run one: its graph (``graph(config) -> graph.Graph``, by
default the SB2G graph that holds every built-in method's edges) and its traced ``MethodFlags``,
which switch the shared graph's edges, choose the initial belief and map (the oracle's certain
knowledge of the building, or nothing) and the scoring (the coverage baseline's inspections on
the way). Methods whose graph builder is the same function compile once together (their flags are
traced); a method with a graph of its own compiles its own program.

``register(Method(...))`` adds one; ``get(name)`` and ``names()`` read the registry, which
``sb2g study --methods``, ``study.StudySpec`` and ``episode.method_flags`` use.

Example (a behaviour and an edge of one's own; README "Your own behaviour")::

    def my_graph(config):
        g = sb2g_graph.build_graph(config)
        return graph.Graph(behaviors=g.behaviors + (my_behaviour,), edges=g.edges + (my_edge,))

    methods.register(methods.Method("sb2g_home", graph=my_graph, flags=methods.get("sb2g").flags))
"""

from __future__ import annotations

import dataclasses
from typing import Callable

from sb2g_jax import sb2g_graph

BUILTIN = ("sb2g", "coverage", "coverage_inspect", "oracle")
# The built-in methods' switches: search, inspect, unconfirmed, on_the_way, oracle, traverse (episode.MethodFlags).
# Every method takes the stairs: the other floor is space to cover too.
_SWITCHES = {"sb2g": (1, 1, 0, 0, 0, 1), "coverage": (0, 0, 0, 1, 0, 1), "coverage_inspect": (0, 1, 0, 0, 0, 1),
             "oracle": (0, 1, 1, 0, 1, 1)}


@dataclasses.dataclass(frozen=True)
class Method:
    """A method of the study.

    ``name``: its registry name. ``flags``: its traced ``episode.MethodFlags`` (with the default
    stair traversal rule; ``episode.method_flags(name, traverse_coverage=...)`` varies it).
    ``graph``: ``graph(config: EpisodeConfig) -> graph.Graph``, the behaviours and edges it runs;
    node 0 must be a coverage behaviour (``coverage.coverage``, whose inputs the stair traversal
    rule reads) and the policies must return ``behaviors.Plan``.
    """

    name: str
    flags: object
    graph: Callable = sb2g_graph.build_graph


_REGISTRY: dict[str, Method] = {}


def register(method: Method, *, overwrite: bool = False) -> Method:
    """Adds ``method`` to the registry and returns it.

    Raises ``TypeError`` for a record that is not a ``Method`` (or flags that are not
    ``MethodFlags``), ``ValueError`` for an empty name, a name with a comma, ``@`` or
    whitespace (the CLI's separators), or a name already registered without ``overwrite``; the
    built-in methods cannot be replaced.
    """
    from sb2g_jax.episode import MethodFlags
    if not isinstance(method, Method):
        raise TypeError(f"methods.register: expected a Method, got {type(method).__name__}")
    name = method.name
    if not isinstance(name, str) or not name or any(c in name for c in ",@ \t\n+"):
        raise ValueError(f"methods.register: name must be a non-empty string without ',', '@', '+' or spaces, "
                         f"got {name!r}")
    if not isinstance(method.flags, MethodFlags):
        raise TypeError(f"methods.register: {name}: flags must be episode.MethodFlags, got {type(method.flags).__name__}")
    if not callable(method.graph):
        raise TypeError(f"methods.register: {name}: graph must be a callable config -> graph.Graph")
    if name in _REGISTRY and (name in BUILTIN or not overwrite):
        raise ValueError(f"methods.register: method {name!r} is already registered"
                         + ("" if name in BUILTIN else " (pass overwrite=True to replace it)"))
    _REGISTRY[name] = method
    return method


def get(name: str) -> Method:
    """The registered method ``name``; ``ValueError`` naming the registered ones otherwise."""
    _builtins()
    try:
        return _REGISTRY[name]
    except (KeyError, TypeError):
        raise ValueError(f"method must be one of {', '.join(names())}, got {name!r}") from None


def names() -> tuple[str, ...]:
    """Registered method names, the built-in four first."""
    _builtins()
    return tuple(_REGISTRY)


def _builtins() -> None:
    if BUILTIN[0] in _REGISTRY:
        return
    import jax.numpy as jnp
    from sb2g_jax.episode import TRAVERSE_COVERAGE, TRAVERSE_FRONTIER, TRAVERSE_HOLD, MethodFlags
    for name in BUILTIN:
        switches = dict(zip(("search", "inspect", "unconfirmed", "on_the_way", "oracle", "traverse"),
                            (jnp.asarray(bool(v)) for v in _SWITCHES[name])))
        _REGISTRY[name] = Method(name=name, flags=MethodFlags(**switches, traverse_coverage=jnp.float32(TRAVERSE_COVERAGE),
                                                              traverse_frontier=jnp.float32(TRAVERSE_FRONTIER),
                                                              traverse_hold=jnp.float32(TRAVERSE_HOLD)))


__all__ = ["BUILTIN", "Method", "register", "get", "names"]
