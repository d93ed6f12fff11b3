"""The contract of an adjoint: how ``solve`` computes derivatives of E_NES.

``solve(system, adjoint=...)`` checks the run (no estimate, no time series, the
names in ``wrt`` are leaves of the system), plans it with those leaves kept as
per-lane values, and hands the flat run to ``adjoint.gradients``. ``Forward`` and
``Reverse`` (``nesjax.engine.sensitivities``) are the two nesjax ships; a subclass
of ``Adjoint`` with its own ``gradients`` is a third, with nothing in ``solve`` to
change (``docs/extending.md``).
"""

from __future__ import annotations

from typing import Any


class Adjoint:
    """The derivatives of a run's E_NES with respect to the leaves ``wrt``.

    Attributes:
        wrt: leaf paths of the system (``"nes[0].alpha"``, ``"structure.k1"``).
        name: a short name for messages and results.
    """

    wrt: tuple[str, ...] = ()
    name = "adjoint"

    def gradients(self, wrt: tuple[str, ...], flat, controller, opts, static, numeric_at: bool) -> tuple[Any, dict]:
        """Run the flat (lanes-first) system and differentiate its E_NES.

        Args:
            wrt: the leaf paths, checked against the system.
            flat: the lanes-first system (``nesjax.engine.plan``).
            controller: the run's step-size controller.
            opts: its ``Options``.
            static: its ``Static`` (planned with ``keep=wrt``).
            numeric_at: the system has one NES whose position is a number.

        Returns:
            ``(Solution, {leaf path: dE_NES / d leaf, lanes first})``.
        """
        raise NotImplementedError
