"""The selection rule (one implementation, in the client package, numpy only): re-exported."""

from forethought_client.selection import Fallback, NoSafeAction, Selection, best_safe_actions, select_action

__all__ = ["Fallback", "NoSafeAction", "Selection", "best_safe_actions", "select_action"]
