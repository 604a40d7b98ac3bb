"""YAML read with a cap on nesting, checked before PyYAML builds anything.

PyYAML's composer and constructor recurse once per nesting level: a file of 5,000
``[`` takes tens of seconds of CPU to reach Python's recursion limit (the deep-list
case of the bad-input corpus took 30 s under tracemalloc and crashed pytest's report).
Its scanner walks the tokens without recursion, so counting the depth there first
refuses such a file in milliseconds. The refusal is a ``RecursionError`` subclass, so
every caller's existing "nested too deeply" handling applies unchanged.
"""

from __future__ import annotations

import yaml

__all__ = ["MAX_YAML_DEPTH", "YamlTooDeep", "load_yaml"]

MAX_YAML_DEPTH = 100  # missions, configs, sweeps and data.yaml are a few levels deep

_OPEN = (yaml.FlowSequenceStartToken, yaml.FlowMappingStartToken,
         yaml.BlockSequenceStartToken, yaml.BlockMappingStartToken)
_CLOSE = (yaml.FlowSequenceEndToken, yaml.FlowMappingEndToken, yaml.BlockEndToken)


class YamlTooDeep(RecursionError):
    """The YAML nests deeper than ``MAX_YAML_DEPTH``."""


def load_yaml(text: str, loader: type = yaml.SafeLoader):
    """``yaml.load(text, loader)`` after checking the nesting depth (``YamlTooDeep``)."""
    depth = 0
    for token in yaml.scan(text, Loader=loader):
        if isinstance(token, _OPEN):
            depth += 1
            if depth > MAX_YAML_DEPTH:
                raise YamlTooDeep(f"YAML nested deeper than {MAX_YAML_DEPTH} levels")
        elif isinstance(token, _CLOSE):
            depth -= 1
    return yaml.load(text, Loader=loader)  # noqa: S506 - loader is SafeLoader or a subclass
