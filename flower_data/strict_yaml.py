"""YAML for files a user hands us (manifests): ``yaml.safe_load``'s loader minus what a hostile or
careless file can do with it, and bounded quoting of values in error messages.

``StrictLoader`` refuses anchors and aliases (a 1 KB "billion laughs" document expands to
gigabytes), merge keys, duplicate keys (YAML keeps the last one silently), nesting deeper than
``MAX_DEPTH`` and integers too long to convert, each as ``YamlRefused`` with its line.
"""

from __future__ import annotations

import reprlib
from typing import Any

import yaml

#: Deepest nesting of YAML collections (a manifest needs 6).
MAX_DEPTH = 32

# repr with caps on string, int and collection sizes and on depth: a quoted value never grows
# with the input (reprlib stops walking a container at the cap, it does not repr it whole).
_REPR = reprlib.Repr()
_REPR.maxstring = _REPR.maxother = 160
_REPR.maxlong = 40
_REPR.maxlist = _REPR.maxtuple = _REPR.maxdict = _REPR.maxset = 8
_REPR.maxlevel = 3


def show(value: Any) -> str:
    """``repr(value)`` for an error message, at most about 200 characters whatever the value."""
    if isinstance(value, str) and len(value) > 160:
        return f"{value[:160]!r}... ({len(value)} chars)"
    text = _REPR.repr(value)
    return text if len(text) <= 200 else f"{text[:200]}..."


def clip(message: str, limit: int = 1000) -> str:
    """An error message from elsewhere (YAML, action spaces, transforms), cut to ``limit``."""
    return message if len(message) <= limit else f"{message[:limit]}... ({len(message)} chars)"


class YamlRefused(Exception):
    """A YAML construct a manifest may not use, at ``line`` (1-based)."""

    def __init__(self, mark: Any, text: str) -> None:
        super().__init__(text)
        self.line, self.text = mark.line + 1, text


class StrictLoader(yaml.SafeLoader):
    """``yaml.safe_load``'s loader, refusing anchors and aliases (billion laughs), merge keys,
    duplicate keys and nesting deeper than ``MAX_DEPTH`` (the composer recurses per level)."""

    def __init__(self, stream: Any) -> None:
        super().__init__(stream)
        self._depth = 0

    def compose_node(self, parent: Any, index: Any) -> Any:
        event = self.peek_event()
        if isinstance(event, yaml.AliasEvent) or getattr(event, "anchor", None) is not None:
            raise YamlRefused(
                event.start_mark,
                "YAML anchors and aliases ('&name', '*name') are not allowed in a manifest; write each value out",
            )
        if not isinstance(event, yaml.MappingStartEvent | yaml.SequenceStartEvent):
            return super().compose_node(parent, index)
        if self._depth >= MAX_DEPTH:
            raise YamlRefused(event.start_mark, f"values nested deeper than {MAX_DEPTH} levels")
        self._depth += 1
        try:
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def construct_mapping(self, node: Any, deep: bool = False) -> Any:
        seen: dict[Any, int] = {}
        for key_node, _ in node.value:
            line = key_node.start_mark.line + 1
            if key_node.tag == "tag:yaml.org,2002:merge":
                raise YamlRefused(key_node.start_mark, "YAML merge keys ('<<') are not allowed in a manifest")
            key = self.construct_object(key_node, deep=True)
            try:
                first = seen.get(key)
            except TypeError:  # an unhashable key: the constructor below says so
                continue
            if first is not None:
                raise YamlRefused(key_node.start_mark, f"duplicate key {show(key)} (first at line {first})")
            seen[key] = line
        return super().construct_mapping(node, deep)

    def construct_yaml_int(self, node: Any) -> Any:
        try:
            return super().construct_yaml_int(node)
        except ValueError as e:  # more digits than Python converts (sys.get_int_max_str_digits)
            raise YamlRefused(node.start_mark, f"integer cannot be read: {clip(str(e), 200)}") from None


StrictLoader.add_constructor("tag:yaml.org,2002:int", StrictLoader.construct_yaml_int)
