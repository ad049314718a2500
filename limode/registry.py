"""One registry style for everything limode looks up by name: learners, presets, benchmarks and
adapter kinds. A leaf module (no other limode imports), so the MoE layers can use it too.

    LEARNERS = Registry("method", load=import_every_module_of_the_package)

    @LEARNERS.register("er")
    class ER(Learner): ...

    LEARNERS["er"]          # an unknown name is a ValueError naming the kind and the known names
    "er" in LEARNERS, sorted(LEARNERS), LEARNERS.names()

`load`, if given, runs once before the first lookup: it imports the modules whose decorators fill
the registry, so a new entry is one new file with its decorator and nothing else.
"""
from __future__ import annotations

from typing import Any, Callable, Iterator


class Registry:
    """name -> a registered object (a class or a factory), with `info` per name (e.g. a preset's
    benchmark, known without building the preset)."""

    def __init__(self, kind: str, load: Callable[[], None] | None = None):
        self.kind = kind
        self._load = load
        self._loading = False
        self._entries: dict[str, Any] = {}
        self.info: dict[str, dict] = {}

    def register(self, name: str, **info) -> Callable:
        """Decorator: register the object under `name` (a second object under a taken name is an error)."""
        def deco(obj):
            if name in self._entries and self._entries[name] is not obj:
                same = getattr(self._entries[name], "__qualname__", None) == getattr(obj, "__qualname__", None)
                if not same:  # a module imported twice (e.g. as __main__) re-registers its own object
                    raise ValueError(f"{self.kind} {name!r} is registered twice: {self._entries[name]!r} and {obj!r}")
            self._entries[name] = obj
            self.info[name] = info
            return obj
        return deco

    def unregister(self, name: str) -> None:
        """Remove `name` (an entry made for one test or session); absent names are ignored."""
        self._entries.pop(name, None)
        self.info.pop(name, None)

    def _loaded(self) -> dict[str, Any]:
        # a lookup while loading (a registering module asking the registry) sees what is there so
        # far; a load that fails is tried again on the next lookup, not left half done
        if self._load is not None and not self._loading:
            self._loading = True
            try:
                self._load()
                self._load = None
            finally:
                self._loading = False
        return self._entries

    def __getitem__(self, name: str):
        entries = self._loaded()
        if name not in entries:
            raise ValueError(f"unknown {self.kind} {name!r}; available: {', '.join(sorted(entries))}")
        return entries[name]

    def __contains__(self, name) -> bool:
        return name in self._loaded()

    def __iter__(self) -> Iterator[str]:
        return iter(list(self._loaded()))

    def __len__(self) -> int:
        return len(self._loaded())

    def names(self) -> list[str]:
        """The registered names, sorted."""
        return sorted(self._loaded())

    def items(self):
        return list(self._loaded().items())
