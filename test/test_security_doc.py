"""docs/security.md quotes what ``make net-test`` runs, verbatim, so the two cannot drift apart.

A quote is the fenced block right after a line ``<!-- verbatim: PATH -->`` (the whole file) or
``<!-- verbatim: PATH#REGION -->`` (the lines of PATH between ``# >>> REGION`` and
``# <<< REGION``). The network test itself (test/net/run_net_test.sh) needs root; this part
runs everywhere.
"""
import os
import re

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DOC = os.path.join(ROOT, "docs", "security.md")
NETNS = "test/net/netns.sh"
RULESET = "docs/ros_firewall.nft"
MARKER = re.compile(r"^\s*<!-- verbatim: (\S+?)(?:#([^>]+?))? -->\s*$")


def _read(rel):
    with open(os.path.join(ROOT, rel)) as f:
        return f.read()


def quotes():
    """(path, region or None, quoted text) for every marker of the doc, in order."""
    lines = _read("docs/security.md").splitlines(True)
    found = []
    for i, line in enumerate(lines):
        m = MARKER.match(line)
        if not m:
            continue
        fence = lines[i + 1]
        assert fence.lstrip().startswith("```"), "line %d: a verbatim marker must be followed by a fence" % (i + 2)
        indent = len(fence) - len(fence.lstrip())
        body = []
        for text in lines[i + 2:]:
            if text.strip() == "```":
                break
            assert not text.strip() or text[:indent].strip() == "", "quote at line %d: indentation" % (i + 1)
            body.append(text[indent:] if text.strip() else "\n")
        else:
            raise AssertionError("line %d: unterminated quote" % (i + 2))
        found.append((m.group(1), m.group(2), "".join(body)))
    return found


def region(text, name):
    lines = text.splitlines(True)
    start, end = "# >>> %s\n" % name, "# <<< %s\n" % name
    assert lines.count(start) == 1 and lines.count(end) == 1, "region %r must appear once" % name
    return "".join(lines[lines.index(start) + 1:lines.index(end)])


def regions(text):
    return [line[len("# >>> "):].rstrip("\n") for line in text.splitlines(True) if line.startswith("# >>> ")]


QUOTES = quotes()


@pytest.mark.parametrize("path,name,quoted", QUOTES, ids=["%s#%s" % (p, n) if n else p for p, n, _ in QUOTES])
def test_quote_is_verbatim(path, name, quoted):
    source = _read(path)
    expected = region(source, name) if name else source
    assert quoted == expected, "docs/security.md's quote of %s%s differs from the file" % (
        path, "#" + name if name else "")


def test_the_ruleset_and_every_region_of_the_network_script_are_quoted():
    quoted = {(p, n) for p, n, _ in QUOTES}
    assert (RULESET, None) in quoted
    names = regions(_read(NETNS))
    assert {"network", "firewall", "firewall off"} <= set(names)
    assert {(NETNS, n) for n in names} <= quoted


def test_the_test_loads_the_quoted_ruleset_file():
    # The firewall region is what run_net_test.sh applies; it must load the file the doc shows,
    # in both namespaces, not a ruleset of its own.
    firewall = region(_read(NETNS), "firewall")
    loads = [line for line in firewall.splitlines() if " nft " in line]
    assert len(loads) == 2 and all(line.endswith("-f " + RULESET) for line in loads)
    assert {"rgnet-robot", "rgnet-operator"} == {line.split()[3] for line in loads}
    script = _read("test/net/run_net_test.sh")
    assert "\nfirewall_on\n" in script and "\nnet_up\n" in script and "\nfirewall_off\n" in script
