"""The scripts' ``--controller module:object`` flag: user control laws beside the paper's.

A spec names a :class:`twipjax.control.interface.Controller` (or a function of no arguments
that returns one) as ``module:object``, e.g. ``twipjax.control.lqr:LQR_TRACTION``; the module is
imported from ``sys.path`` with the current directory appended, so ``mylaw.py`` in the working
directory is ``--controller mylaw:LAW``. :func:`load` checks every spec before any jit and stops
with one line naming the flag (``SystemExit``) when a spec is malformed, its module or object
is missing, the object is not a Controller, or two laws (or a law and a reserved name of the
script, e.g. ``proposed``) share a name. :func:`params_json` writes a law's parameters as nested
lists for the resolved configurations.
"""

from __future__ import annotations

import os
import sys

FLAG = "--controller"


def add_argument(ap, what: str) -> None:
    """The repeatable ``--controller MODULE:OBJECT`` flag; ``what``: what it does in this script."""
    ap.add_argument("--controller", action="append", default=[], metavar="MODULE:OBJECT",
                    help=f"a user control law (twipjax.control.interface.Controller), e.g. "
                         f"twipjax.control.lqr:LQR_TRACTION; {what}")


def check_syntax(specs) -> None:
    """``SystemExit`` (one line) for a spec that is not ``module:object`` (no import yet)."""
    for spec in specs:
        module, sep, attr = spec.partition(":")
        if not sep or not module.strip() or not attr.strip():
            raise SystemExit(f"{FLAG} {spec!r}: expected MODULE:OBJECT, e.g. "
                             "twipjax.control.lqr:LQR_TRACTION")


def _one_line(text: str, limit: int = 300) -> str:
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def load(specs, reserved=(), *, allow_slash: bool = True) -> list:
    """``[(spec, Controller)]`` for the specs, checked (``interface.load_controller``).

    ``SystemExit`` with one line naming the flag on a malformed spec, a module that does not
    import, a missing object, an object that is not a Controller, a name in ``reserved``, a name
    two specs share, or (``allow_slash`` False) a name with a ``/``."""
    from twipjax.control.interface import load_controller

    check_syntax(specs)
    cwd = os.getcwd()
    if cwd not in sys.path:
        sys.path.append(cwd)
    out, seen = [], {}
    for spec in specs:
        try:
            ctrl = load_controller(spec)
        except ValueError as e:  # load_controller's message starts "controller 'SPEC': "
            reason = str(e).removeprefix(f"controller {spec!r}: ")
            raise SystemExit(f"{FLAG} {spec}: {_one_line(reason)}") from None
        except Exception as e:  # noqa: BLE001 - the user's module or factory failed: say so, once
            raise SystemExit(f"{FLAG} {spec}: {type(e).__name__} while loading it: "
                             f"{_one_line(e)}") from None
        name = ctrl.name
        if not isinstance(name, str) or not name.strip():
            raise SystemExit(f"{FLAG} {spec}: the controller needs a non-empty name")
        if name in reserved:
            raise SystemExit(f"{FLAG} {spec}: its name {name!r} is taken by a built-in "
                             f"controller ({', '.join(sorted(reserved))}); give it another name "
                             "(Controller(..., name=...) or controller.replace(name=...))")
        if name in seen:
            raise SystemExit(f"{FLAG} {spec}: its name {name!r} is also the name of {FLAG} "
                             f"{seen[name]}; every controller of a study needs its own name")
        if not allow_slash and "/" in name:
            raise SystemExit(f"{FLAG} {spec}: its name {name!r} may not contain '/'")
        seen[name] = spec
        out.append((spec, ctrl))
    return out


def params_json(tree):
    """A parameter pytree as JSON: NamedTuples and dicts as objects, sequences as lists, arrays
    as (nested) lists of numbers, None as null."""
    import numpy as np

    if tree is None:
        return None
    if isinstance(tree, tuple) and hasattr(tree, "_fields"):
        return {k: params_json(v) for k, v in zip(tree._fields, tree)}
    if isinstance(tree, dict):
        return {str(k): params_json(v) for k, v in tree.items()}
    if isinstance(tree, (list, tuple)):
        return [params_json(v) for v in tree]
    if hasattr(tree, "__dataclass_fields__"):
        return {k: params_json(getattr(tree, k)) for k in tree.__dataclass_fields__}
    return np.asarray(tree).tolist()


def describe(users) -> list:
    """The resolved configuration's record of the user laws: spec, name, dt and params."""
    return [{"spec": spec, "name": c.name, "dt": float(c.dt), "params": params_json(c.params)}
            for spec, c in users]


def cast_floats(tree, dtype):
    """``tree`` with its floating-point leaves as ``dtype`` jax arrays (others kept as arrays)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    return jax.tree.map(lambda x: jnp.asarray(x) if np.asarray(x).dtype.kind in "iub"
                        else jnp.asarray(x, dtype), tree)
