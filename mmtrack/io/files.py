"""Reading the user's text files, with one-line errors that name the file."""

from __future__ import annotations

import csv
from pathlib import Path

import yaml

from mmtrack.errors import InputFileError


def read_text(path: str | Path, error: type[InputFileError] = InputFileError, encoding: str = "utf-8") -> str:
    path = Path(path)
    try:
        return path.read_text(encoding=encoding)
    except FileNotFoundError:
        raise error(path, "no such file") from None
    except IsADirectoryError:
        raise error(path, "is a folder, not a file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise error(path, f"cannot read: {exc}") from None


def read_yaml(path: str | Path, error: type[InputFileError] = InputFileError) -> object:
    """Parsed YAML; a syntax error names its line."""
    text = read_text(path, error)
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise error(Path(path), f"not valid YAML{where}") from None


def read_csv_rows(path: str | Path, encoding: str = "utf-8") -> list[list[str]]:
    """Every row of a CSV file (``utf-8-sig`` drops a byte-order mark, as Windows tools write)."""
    return list(csv.reader(read_text(path, encoding=encoding).splitlines()))
