from acot.models.acot import ACoTPolicy

__all__ = ["ACoTPolicy"]
