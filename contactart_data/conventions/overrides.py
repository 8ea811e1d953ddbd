"""The `--set key.sub=value` syntax that recipes (`contactart run`) and model configs (`contactart train`) share:
the value is YAML, the key a dotted path into the mapping, made where missing."""

from __future__ import annotations

import re
from typing import Any

import yaml

from contactart_data.errors import ContactArtError

# PyYAML follows YAML 1.1, whose floats need a dot: `3e-4` loads as the string "3e-4" (YAML 1.2 and Python read
# a float). A value of exactly that shape is read as the float it spells.
_EXPONENT_FLOAT = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+")


def yaml_float(value: Any) -> Any:
    """`value`, or the float it spells when it is a string like "3e-4" (see above)."""
    if isinstance(value, str) and _EXPONENT_FLOAT.fullmatch(value.strip()):
        return float(value)
    return value


def set_dotted(values: dict[str, Any], assignment: str, error: type[ContactArtError] = ContactArtError) -> None:
    """Apply one `key.sub=value` override to `values` in place; a malformed one raises `error`."""
    if "=" not in assignment:
        raise error(f"--set {assignment!r}: use key.subkey=value")
    key, raw = assignment.split("=", 1)
    try:
        value = yaml_float(yaml.safe_load(raw))
    except yaml.YAMLError:
        raise error(f"--set {assignment!r}: the value is not valid YAML") from None
    node = values
    parts = key.strip().split(".")
    for part in parts[:-1]:
        if not isinstance(node.get(part), dict):
            node[part] = {}
        node = node[part]
    node[parts[-1]] = value
