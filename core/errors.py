"""Errors that caveflow reports to a user about their input.

`CaseError` is raised for anything wrong with a case: a table, a column, a value, a key of
`case.toml`. It always names the file and, where they apply, the row and column, and says
what was expected. The command line turns it into one paragraph on stderr and exit status 2.
"""

from __future__ import annotations

from pathlib import Path

EXIT_BAD_INPUT = 2


class CaseError(ValueError):
    """Bad input in a case: names the file, the row and column at fault, and what was expected.

    Parameters
    ----------
    path
        The file at fault (a table or `case.toml`).
    message
        What is wrong and what was expected.
    row
        1-based data row (the header is not counted); for CSV files the line number is
        reported too (row + 1).
    column
        The column at fault, as named in the file; for `case.toml`, the dotted key.
    """

    def __init__(
        self,
        path: str | Path,
        message: str,
        *,
        row: int | None = None,
        column: str | None = None,
    ) -> None:
        self.path = Path(path)
        self.row = row
        self.column = column
        self.message = message
        super().__init__(self.describe())

    def __reduce__(self):
        # rebuilt from its fields, so an error raised in a worker process reaches the caller
        # whole (the default rebuilds from `args`, the one formatted string, and fails)
        return (_rebuild_case_error, (str(self.path), self.message, self.row, self.column))

    def describe(self) -> str:
        where = [str(self.path)]
        if self.row is not None:
            if self.path.suffix.lower() == ".csv":
                where.append(f"row {self.row} (line {self.row + 1})")
            else:
                where.append(f"row {self.row}")
        if self.column is not None:
            noun = "key" if self.path.suffix.lower() == ".toml" else "column"
            where.append(f"{noun} '{self.column}'")
        return f"{', '.join(where)}: {self.message}"


def _rebuild_case_error(path: str, message: str, row: int | None, column: str | None) -> CaseError:
    return CaseError(path, message, row=row, column=column)


class PluginError(RuntimeError):
    """A rule set failed while a run was in progress; the run stops and names the rule."""


class SchedulerError(Exception):
    """The Dask scheduler named on the command line cannot be reached (exit status 2)."""
