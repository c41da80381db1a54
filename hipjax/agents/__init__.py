"""The agents. Per-family constants live beside the agent that owns them, as tables keyed by
the full family name; `family_value` is the one lookup."""


def family_value(table: dict, family: str, default: float) -> float:
    """The table's value for `family`, or `default` for a family the paper gives none
    (user-registered families, walker walk/stand)."""
    return float(table.get(family, default))
