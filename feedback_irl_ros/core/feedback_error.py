"""The error of a feedback item that does not fit the MDP (apart, so that every feedback module can raise it)."""

__all__ = ["FeedbackError"]


class FeedbackError(ValueError):
    """A feedback item is inconsistent with the MDP; ``field`` names the culprit."""

    def __init__(self, field_name: str, reason: str) -> None:
        super().__init__(f"{field_name}: {reason}")
        self.field = field_name
        self.reason = reason
