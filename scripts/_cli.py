"""What the scripts in this folder share (a helper, not a command): a parser whose `--help` is the
script's docstring and whose usage errors are one line, the one-line error exit, and the checks
on the files a script reads and the file it writes (a new file or its own earlier output, never an
input; written atomically by `limode.utils.write_json_atomic`).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:  # limode from this checkout
    sys.path.insert(0, str(ROOT))


class BadInput(ValueError):
    """A bad argument or input file: one line on stderr, exit 2, nothing written."""


class Parser(argparse.ArgumentParser):
    """The script's docstring as its help (first paragraph: description; the rest: epilog), and a
    usage error as one line, exit 2."""

    def __init__(self, script: str, doc: str, **kw):
        first, _, rest = doc.strip().partition("\n\n")
        super().__init__(prog=Path(script).name, description=first, epilog=rest or None,
                         formatter_class=argparse.RawDescriptionHelpFormatter, **kw)

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def fail(prog: str, e: BaseException) -> int:
    """Print `e` as one line, `PROG: error: ...`, and return the exit status 2."""
    text = " ".join(str(e).split()) or type(e).__name__
    print(f"{prog}: error: {text}", file=sys.stderr)
    return 2


def directory(path, what: str) -> Path:
    """`path` as an existing directory, else BadInput naming it and what was expected."""
    path = Path(path)
    if not path.exists():
        raise BadInput(f"{path}: no such directory ({what} expected)")
    if not path.is_dir():
        raise BadInput(f"{path} is a file; {what} (a directory) expected")
    return path


def json_object(path, what: str, keys: tuple[str, ...] = ()) -> dict:
    """The JSON object in `path` holding `keys`; a missing, unreadable or non-JSON file, another
    JSON value or a missing key is BadInput naming the file (and the key) and what was expected."""
    path = Path(path)
    if not path.is_file():
        raise BadInput(f"{path}: {'is a directory' if path.is_dir() else 'no such file'} ({what} expected)")
    try:
        obj = json.loads(path.read_text())
    except UnicodeDecodeError:
        raise BadInput(f"{path}: not a text file ({what} expected)") from None
    except json.JSONDecodeError as e:
        raise BadInput(f"{path}: not valid JSON ({e}; {what} expected)") from None
    except OSError as e:
        raise BadInput(f"{path}: cannot be read ({e.strerror or e})") from None
    if not isinstance(obj, dict):
        raise BadInput(f"{path}: expected {what} (a JSON object), got a JSON {type(obj).__name__}")
    for k in keys:
        if k not in obj:
            raise BadInput(f"{path}: no {k!r} key ({what} expected)")
    return obj


def output_file(path, flag: str, own_keys: tuple[str, ...], inputs=()) -> Path:
    """Where a script may write its JSON: a new file (its missing folders are created when it is
    written), or an earlier output of the same script (a JSON object with `own_keys`); never an
    input, a folder or another file. Checked before the work, so a bad path costs no run."""
    path = Path(path)
    if any(path.resolve() == Path(p).resolve() for p in inputs):
        raise BadInput(f"{flag} {path} is also an input; give the output a path of its own")
    if path.is_dir():
        raise BadInput(f"{flag} {path} is a directory; give a file path")
    folder = path.parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    if not folder.is_dir():
        raise BadInput(f"{flag} {path}: {folder} is a file, not a folder")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise BadInput(f"{flag} {path}: the folder {folder} is not writable")
    if path.exists():
        try:
            ours = isinstance(d := json.loads(path.read_text()), dict) and all(k in d for k in own_keys)
        except (OSError, ValueError):
            ours = False
        if not ours:
            raise BadInput(f"{flag} {path} exists and is not this script's earlier output (a JSON object with "
                           f"{', '.join(own_keys)}): not overwritten; give a new path")
    return path
