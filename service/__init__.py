"""Stereo ranging service for small robots."""

__version__ = "0.1.0"


def lazy_face(namespace: dict, public: dict[str, str]):
    """A package face's ``__getattr__`` and ``__dir__`` (PEP 562): each public name imported from its
    module (``public``: name → submodule) on first use and kept in ``namespace`` (the package's globals)."""
    from importlib import import_module

    package = namespace["__name__"]

    def __getattr__(name: str):
        module = public.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(import_module(f"{package}.{module}"), name)
        namespace[name] = value
        return value

    def __dir__() -> list[str]:
        return sorted(set(namespace) | set(public))

    return __getattr__, __dir__
