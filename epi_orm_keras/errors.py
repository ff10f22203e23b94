"""The base of every error this package raises about a user's input."""


class EpiOrmError(Exception):
    """A problem with a file, a flag or a setting, worded for the user.

    Every project error subclasses it beside the builtin it behaves as
    (``ValueError`` for bad content, ``OSError`` for a folder or a lock), so a
    CLI catches ``(EpiOrmError, OSError)`` and prints one line; anything else is
    a bug and keeps its traceback.
    """


def one_line(exc: BaseException) -> str:
    """``exc`` as one line: an OSError names its file when it has one."""
    if isinstance(exc, OSError) and exc.strerror:
        text = exc.strerror
        if exc.filename and str(exc.filename) not in text:
            text = f"{exc.filename}: {text}"
        return text
    return str(exc)


class RuntimeSettingError(EpiOrmError, ValueError):
    """A backend, precision or batch that cannot run in this process or machine."""
