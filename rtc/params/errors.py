"""The one error the parameter and status blocks raise."""

__all__ = ["ParamError"]


class ParamError(ValueError):
    """A parameter or status block operation was refused.

    The message names ``loop.proc.param``, the offending value and what is allowed,
    so it can be shown to an operator as it is (the zenoh gateway forwards it verbatim).
    """
