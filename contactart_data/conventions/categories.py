"""The object categories: one tuple, mirrored by the `enum`s of the JSON schemas (a test keeps them equal)."""

from __future__ import annotations

from contactart_data.errors import ContactArtError

CATEGORIES: tuple[str, ...] = ("laptop", "drawer", "safe", "microwave", "trashcan")


def check_category(category: str, error: type[ContactArtError] = ContactArtError) -> str:
    """Return `category`, or raise `error` naming it and the known ones."""
    if category not in CATEGORIES:
        raise error(f"unknown category {category!r}; known: {', '.join(CATEGORIES)}")
    return category
