"""Strict YAML configuration.

Every config file in ``config/`` is a mapping of sections; each module that owns a section
describes it with a ``Schema`` (key -> ``Field``). Loading checks the file against the schema:
an unknown key (usually a typo), a wrong type or a value out of range raises ``ConfigError``
with the file, the dotted key and what would be accepted, so a user is told how to fix it
before anything moves.
"""
import math
import os

import yaml


class ConfigError(ValueError):
    """A config file or value that cannot be used; the message names the key and the fix."""


class Field:
    """One config key: its type, default, bounds, allowed choices and a one-line meaning."""

    def __init__(self, kind, default, help, low=None, high=None, choices=None, length=None):
        self.kind = kind  # float, int, bool, str, list
        self.default = default
        self.help = help
        self.low = low
        self.high = high
        self.choices = choices
        self.length = length

    def check(self, where, value):
        if self.kind is float:
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ConfigError("%s: expected a number, got %r" % (where, value))
            value = float(value)
            if not math.isfinite(value):
                raise ConfigError("%s: must be finite, got %r" % (where, value))
        elif self.kind is int:
            if isinstance(value, bool) or not isinstance(value, int):
                raise ConfigError("%s: expected an integer, got %r" % (where, value))
        elif self.kind is bool:
            if not isinstance(value, bool):
                raise ConfigError("%s: expected true or false, got %r" % (where, value))
        elif self.kind is str:
            if not isinstance(value, str):
                raise ConfigError("%s: expected a string, got %r" % (where, value))
        elif self.kind is list:
            if not isinstance(value, (list, tuple)):
                raise ConfigError("%s: expected a list, got %r" % (where, value))
            if self.length is not None and len(value) != self.length:
                raise ConfigError("%s: expected %d values, got %d" % (where, self.length, len(value)))
            out = []
            for i, v in enumerate(value):
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                    raise ConfigError("%s[%d]: expected a finite number, got %r" % (where, i, v))
                out.append(float(v))
            value = out
        if self.choices is not None and value not in self.choices:
            raise ConfigError("%s: %r is not one of %s" % (where, value, list(self.choices)))
        if self.low is not None or self.high is not None:
            values = value if isinstance(value, list) else [value]
            for v in values:
                if (self.low is not None and v < self.low) or (self.high is not None and v > self.high):
                    raise ConfigError(
                        "%s: %r is out of range [%s, %s] (%s)" % (where, value, self.low, self.high, self.help)
                    )
        return value


def validate_section(values, schema, where):
    """Check a mapping against a schema; returns a dict with defaults filled in."""
    if values is None:
        values = {}
    if not isinstance(values, dict):
        raise ConfigError("%s: expected a mapping of keys, got %r" % (where, values))
    unknown = sorted(set(values) - set(schema))
    if unknown:
        raise ConfigError(
            "%s: unknown key(s) %s; known keys: %s" % (where, unknown, ", ".join(sorted(schema)))
        )
    out = {}
    for key, field in schema.items():
        value = values.get(key, field.default)
        out[key] = field.check("%s.%s" % (where, key), value)
    return out


def load_yaml(path):
    """Read a YAML mapping; a missing or malformed file raises ConfigError naming it."""
    if not os.path.isfile(path):
        raise ConfigError("config file %s does not exist" % path)
    try:
        with open(path) as stream:
            data = yaml.safe_load(stream)
    except yaml.YAMLError as exc:
        raise ConfigError("config file %s is not valid YAML: %s" % (path, exc))
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError("config file %s must hold a mapping of sections" % path)
    return data


def load_config(path, schemas):
    """Load ``path`` and validate each section named in ``schemas`` (name -> schema).

    Sections the file lacks take their defaults; sections the file has but no schema names are
    an error.
    """
    data = load_yaml(path)
    unknown = sorted(set(data) - set(schemas))
    if unknown:
        raise ConfigError(
            "%s: unknown section(s) %s; known sections: %s" % (path, unknown, ", ".join(sorted(schemas)))
        )
    return {name: validate_section(data.get(name), schema, "%s: %s" % (os.path.basename(path), name))
            for name, schema in schemas.items()}
