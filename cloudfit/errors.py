"""One error type for bad user input: a single readable line naming the file, the key, what was
expected and what was found, and how to fix it. The CLI prints it without a traceback."""

from __future__ import annotations


class CloudfitInputError(ValueError):
    """Bad input (scene file, grid file, target image, config)."""

    def __init__(self, message: str, *, file: str | None = None, key: str | None = None,
                 expected: str | None = None, got: object = None, fix: str | None = None):
        parts = []
        if file:
            parts.append(str(file))
        if key:
            parts.append(f"key '{key}'")
        head = ": ".join(parts)
        text = f"{head}: {message}" if head else message
        if expected is not None:
            text += f" (expected {expected}, got {got!r})"
        if fix:
            text += f"; {fix}"
        super().__init__(text)
        self.file, self.key, self.expected, self.got, self.fix = file, key, expected, got, fix
