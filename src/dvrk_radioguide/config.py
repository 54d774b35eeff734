"""Strict YAML configuration.

Every config file in ``config/`` is a mapping of sections; each module that owns a section
describes it with a ``Schema`` (key -> ``Field``). Loading checks the file against the schema:
an unknown key (usually a typo), a wrong type or a value out of range raises ``ConfigError``
with the file, the dotted key and what would be accepted, so a user is told how to fix it
before anything moves.

The same ``Field`` describes a node's private parameters (``run/params.py``): ``Field.param``
reads one, from text too, and ``ParamError`` names ``~<name>`` and the fix.
"""
import collections
import difflib
import math
import os

import yaml


class ConfigError(ValueError):
    """A config file or value that cannot be used; the message names the key and the fix."""


#: What a node parameter's default may depend on: whether ROS time is simulated, and the
#: simulated clock's step (s).
Clock = collections.namedtuple("Clock", "use_sim_time step")


class ParamError(ConfigError):
    """A node parameter that cannot be used; the message names ``~<name>`` and the fix."""


class _Invalid(Exception):
    """A value a ``Field`` cannot take: ``problem`` says why, ``fix`` (or None) what to give."""

    def __init__(self, problem, fix=None):
        super().__init__(problem)
        self.problem = problem
        self.fix = fix


#: ``Field.param``'s value for a parameter that was not given.
NOT_GIVEN = object()
#: The values a boolean node parameter may be given as text (``_dry_run:=yes``).
_TRUE_WORDS, _FALSE_WORDS = ("true", "1", "yes"), ("false", "0", "no")


def did_you_mean(name, known, prefix=""):
    """`` (did you mean <prefix>X?)`` for the known name X closest to a mistyped ``name``, or ``""``."""
    close = difflib.get_close_matches(str(name), list(known), n=1)
    return " (did you mean %s%s?)" % (prefix, close[0]) if close else ""


class Field:
    """One setting, a key of a YAML config section or a private parameter of a node.

    ``kind``: float, int, bool, str or list (a list of numbers). ``default``: the value when the
    setting is absent; for a node parameter it may be a function ``default(values, clock)`` of
    the parameters read before it and the ``Clock`` (when it depends on simulated time or on
    another parameter). ``low``/``high``: bounds (of every element of a list); ``choices``: the
    allowed values; ``length``: of a list; ``help``: its meaning, in one line.

    Node parameters only: ``optional`` (None, or an empty string, means "not given": the value
    is None), ``item`` (what a list's elements are, for the messages: "joint values") and
    ``fix`` (what a message proposes for a bad value; default "set it to <help>").

    ``check(where, value)`` validates a YAML value strictly (its type as YAML gives it);
    ``param(name, value, values, clock)`` reads a node parameter, which may also come as text
    (``_rate:=20`` from a launch file that quotes it). Both raise ``ConfigError`` naming the
    key or ``~name``.
    """

    def __init__(self, kind, default, help, low=None, high=None, choices=None, length=None, optional=False,
                 item="numbers", fix=None):
        self.kind = kind
        self.default = default
        self.help = help
        self.low = low
        self.high = high
        self.choices = choices
        self.length = length
        self.optional = optional
        self.item = item
        self.fix = fix

    # -- YAML ---------------------------------------------------------------------------------
    def check(self, where, value):
        """A YAML value, checked strictly; ConfigError ``<where>: <problem>``."""
        try:
            return self._validate(value, text=False, where=where)
        except _Invalid as exc:
            raise ConfigError("%s: %s" % (where, exc.problem))

    # -- node parameters ----------------------------------------------------------------------
    def param(self, name, value=NOT_GIVEN, values=None, clock=None):
        """The node parameter ``~name`` given as ``value`` (``NOT_GIVEN``: its default); ParamError
        ``parameter ~name: <problem>. Fix: <fix>``. A default that is a function is computed
        from ``values`` (the parameters read so far) and ``clock`` (a ``Clock``), also for a value
        given as None, and is not range-checked."""
        if value is NOT_GIVEN:
            value = self.default
        if callable(self.default) and (value is None or value is self.default):
            return self.default(values or {}, clock)
        try:
            return self._validate(value, text=True, where=None)
        except _Invalid as exc:
            raise ParamError("parameter ~%s: %s. Fix: %s" % (name, exc.problem, exc.fix or self._fix(name)))

    def _fix(self, name):
        if self.fix is not None:
            return self.fix.replace("{name}", name)
        if self.kind is bool:
            return "_%s:=true or _%s:=false" % (name, name)
        return "set it to %s" % self.help

    # -- the checks -----------------------------------------------------------------------------
    def _validate(self, value, text, where):
        if self.optional and (value is None or (text and isinstance(value, str) and not value.strip())):
            return None
        kind = self.kind
        if kind is float or (kind is int and text):
            value = self._number(value, text)
        elif kind is int:
            if isinstance(value, bool) or not isinstance(value, int):
                raise _Invalid("expected an integer, got %r" % (value,))
        elif kind is bool:
            value = self._bool(value, text)
        elif kind is str:
            value = self._string(value, text)
        elif kind is list:
            value = self._list(value, text, where)
        if self.choices is not None and value not in self.choices:
            if text:  # "'gauss' is not paper, poisson or none"
                names = [str(c) for c in self.choices if c != ""]
                raise _Invalid("%r is not %s" % (value, " or ".join(filter(None, [", ".join(names[:-1]), names[-1]]))))
            raise _Invalid("%r is not one of %s" % (value, list(self.choices)))
        if self.low is not None or self.high is not None:
            for v in value if isinstance(value, list) else [value]:
                if (self.low is not None and v < self.low) or (self.high is not None and v > self.high):
                    if text:
                        raise _Invalid("%r is out of range [%s, %s]" % (value, self.low, self.high),
                                       "a value within [%s, %s] (%s)" % (self.low, self.high, self.help))
                    raise _Invalid("%r is out of range [%s, %s] (%s)" % (value, self.low, self.high, self.help))
        return value

    def _number(self, value, text):
        given = value
        if text and isinstance(value, str):
            try:
                value = float(value.strip())
            except ValueError:
                raise _Invalid("expected a number, got %r" % (given,))
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise _Invalid("expected a number, got %r" % (given,))
        value = float(value)
        if not math.isfinite(value):
            raise _Invalid("must be finite, got %r" % (value,))
        if self.kind is int:
            if value != int(value):
                raise _Invalid("expected a whole number, got %r" % (value,))
            value = int(value)
        return value

    @staticmethod
    def _bool(value, text):
        if isinstance(value, bool):
            return value
        if text and isinstance(value, int) and value in (0, 1):
            return bool(value)
        if text and isinstance(value, str) and value.strip().lower() in _TRUE_WORDS + _FALSE_WORDS:
            return value.strip().lower() in _TRUE_WORDS
        raise _Invalid("expected true or false, got %r" % (value,))

    @staticmethod
    def _string(value, text):
        if not text:
            if not isinstance(value, str):
                raise _Invalid("expected a string, got %r" % (value,))
            return value
        if value is None:
            value = ""
        if isinstance(value, bool) or not isinstance(value, (str, int, float)):
            raise _Invalid("expected a string, got %r" % (value,))
        return str(value).strip()

    def _list(self, value, text, where):
        if text:
            if isinstance(value, str):
                try:
                    value = yaml.safe_load(value)
                except yaml.YAMLError:
                    raise _Invalid("cannot be read as a list: %r" % (value,))
            if not isinstance(value, (list, tuple)) or (self.length is not None and len(value) != self.length) or any(
                    isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) for v in value):
                count = "" if self.length is None else "%d " % self.length
                raise _Invalid("expected %sfinite %s, got %r" % (count, self.item, value))
            return [float(v) for v in value]
        if not isinstance(value, (list, tuple)):
            raise _Invalid("expected a list, got %r" % (value,))
        if self.length is not None and len(value) != self.length:
            raise _Invalid("expected %d values, got %d" % (self.length, len(value)))
        out = []
        for i, v in enumerate(value):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ConfigError("%s[%d]: expected a finite number, got %r" % (where, i, v))
            out.append(float(v))
        return out


def validate_section(values, schema, where):
    """Check a mapping against a schema; returns a dict with defaults filled in."""
    if values is None:
        values = {}
    if not isinstance(values, dict):
        raise ConfigError("%s: expected a mapping of keys, got %r" % (where, values))
    unknown = sorted(set(values) - set(schema))
    if unknown:
        raise ConfigError(
            "%s: unknown key(s) %s%s; known keys: %s" % (where, unknown, did_you_mean(unknown[0], schema),
                                                        ", ".join(sorted(schema)))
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
