"""Where the package's files are: config/, urdf/, policies/, launch/ and the record folder.

The code and its data travel separately once the package is installed: catkin installs the
Python modules to ``<prefix>/lib/python3/dist-packages`` and config, urdf, launch and policies
to ``<prefix>/share/dvrk_radioguide``. So the data folder is found, in this order:

1. ``$DVRK_RADIOGUIDE_SHARE``, when set (a deployment that keeps its files elsewhere);
2. the source tree this module was loaded from (development and catkin's devel space: the
   folder two levels above ``src/dvrk_radioguide`` holding ``package.xml``);
3. the install space: ``<prefix>/share/dvrk_radioguide`` for the prefix this module was
   installed under, then for every prefix on ``$CMAKE_PREFIX_PATH`` (what ``setup.bash`` of
   an install space sets).

A file named relative to the package (``policies/hybrid_ppo.pt`` in a config file) is looked up
there; an absolute one is taken as given.
"""
import os

PACKAGE = "dvrk_radioguide"
ENV_SHARE = "DVRK_RADIOGUIDE_SHARE"

#: Default base folder of the run records (docs/run_records.md); ``~`` is expanded on use.
DEFAULT_RECORD_DIR = os.path.join("~", ".ros", PACKAGE, "runs")


class PackageFilesError(RuntimeError):
    """The package's data folder cannot be found: the installation is incomplete."""


def _is_package_root(folder):
    return os.path.isfile(os.path.join(folder, "package.xml")) and os.path.isdir(os.path.join(folder, "config"))


def _candidates():
    env = os.environ.get(ENV_SHARE)
    if env:
        yield os.path.abspath(os.path.expanduser(env))
    here = os.path.dirname(os.path.abspath(__file__))
    # Source tree (or catkin's devel space, whose package links back to it), without and with
    # symlinks resolved: a workspace may link only some of the package's folders.
    for folder in (here, os.path.dirname(os.path.realpath(__file__))):
        yield os.path.abspath(os.path.join(folder, "..", ".."))
    # Install space: <prefix>/lib/pythonX/dist-packages/dvrk_radioguide/paths.py
    prefix = os.path.abspath(os.path.join(here, "..", "..", "..", ".."))
    yield os.path.join(prefix, "share", PACKAGE)
    for prefix in os.environ.get("CMAKE_PREFIX_PATH", "").split(os.pathsep):
        if prefix:
            yield os.path.join(prefix, "share", PACKAGE)


_ROOT = []


def package_root():
    """The folder holding config/, urdf/, launch/ and policies/ (found once, then cached)."""
    if not _ROOT:
        tried = []
        for folder in _candidates():
            if _is_package_root(folder):
                _ROOT.append(folder)
                break
            tried.append(folder)
        else:
            raise PackageFilesError(
                "the %s data folder (config/, urdf/, policies/) was not found; looked in %s. Fix: install the "
                "package completely (catkin install puts it in <prefix>/share/%s), source its setup.bash, or set "
                "%s to the folder" % (PACKAGE, ", ".join(tried), PACKAGE, ENV_SHARE))
    return _ROOT[0]


def package_file(*parts):
    """Absolute path of a file shipped with the package, e.g. ``package_file("config", "probe.yaml")``."""
    return os.path.join(package_root(), *parts)


def resolve(path):
    """``path`` as given when absolute, else relative to the package's data folder."""
    path = os.path.expanduser(os.fspath(path))
    return path if os.path.isabs(path) else package_file(path)


def config_file(name):
    """One of the shipped config files: ``config_file("probe.yaml")``."""
    return package_file("config", name)


def record_base(path=None):
    """The base folder of the run records: ``path`` (``~`` expanded), or the default."""
    return os.path.abspath(os.path.expanduser(path or DEFAULT_RECORD_DIR))
