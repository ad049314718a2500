"""A LIBERO task's goal, read from its BDDL file: the (:goal ...) predicates."""
from __future__ import annotations

from typing import Optional

Goal = list[tuple[str, tuple[str, ...]]]


def _sexpr(text: str) -> list:
    """Parse a (small) s-expression string into nested lists of tokens."""
    tokens = text.replace("(", " ( ").replace(")", " ) ").split()
    stack: list[list] = [[]]
    for tok in tokens:
        if tok == "(":
            stack.append([])
        elif tok == ")":
            if len(stack) == 1:
                raise ValueError("unbalanced ')' in BDDL text")
            done = stack.pop()
            stack[-1].append(done)
        else:
            stack[-1].append(tok)
    if len(stack) != 1:
        raise ValueError("unbalanced '(' in BDDL text")
    return stack[0]


def _find_goal(tree: list) -> Optional[list]:
    for node in tree:
        if isinstance(node, list):
            if node and node[0] == ":goal":
                return node
            found = _find_goal(node)
            if found is not None:
                return found
    return None


def parse_goal(bddl_text: str) -> Goal:
    """The conjunction in a BDDL `(:goal ...)` as [(predicate, args)], predicates lower-case.

    LIBERO's goals are conjunctions of atoms (`(And (In a b) (Close c))`); anything else
    (Or, Not) would change the meaning of a plan built atom by atom, so it is refused.
    """
    goal = _find_goal(_sexpr(bddl_text))
    if goal is None:
        raise ValueError("BDDL text has no (:goal ...) section")
    out: Goal = []

    def walk(node: list) -> None:
        if not node or not isinstance(node[0], str):
            raise ValueError(f"malformed goal expression {node!r}")
        head = node[0].lower()
        if head == "and":
            for child in node[1:]:
                walk(child)
        elif head in ("or", "not", "imply", "forall", "exists"):
            raise ValueError(f"goal connective {node[0]!r} is not supported (only conjunctions)")
        else:
            if not all(isinstance(a, str) for a in node[1:]):
                raise ValueError(f"malformed goal atom {node!r}")
            out.append((head, tuple(node[1:])))

    for expr in goal[1:]:
        walk(expr)
    return out
