"""The lifecycle state machine every device shares (ros2_control style)."""

from __future__ import annotations

from hilctl.drivers.interfaces import LifecycleError, LifecycleState

_ALLOWED = {
    "configure": (LifecycleState.UNCONFIGURED,),
    "activate": (LifecycleState.INACTIVE,),
    "deactivate": (LifecycleState.ACTIVE,),
}
_AFTER = {"configure": LifecycleState.INACTIVE, "activate": LifecycleState.ACTIVE,
          "deactivate": LifecycleState.INACTIVE}


class Lifecycle:
    """Subclasses implement ``_on_configure``/``_on_activate``/``_on_deactivate``/``_on_close``;
    the public methods check the state first, so a wrong call fails loudly, never half-done."""

    _state = LifecycleState.UNCONFIGURED

    @property
    def state(self) -> LifecycleState:
        return self._state

    def _transition(self, name: str) -> None:
        if self._state not in _ALLOWED[name]:
            raise LifecycleError(f"{type(self).__name__}.{name}() in state "
                                 f"{self._state.value}; allowed from "
                                 f"{', '.join(s.value for s in _ALLOWED[name])}")
        getattr(self, f"_on_{name}")()
        self._state = _AFTER[name]

    def configure(self) -> None:
        self._transition("configure")

    def activate(self) -> None:
        self._transition("activate")

    def deactivate(self) -> None:
        self._transition("deactivate")

    def close(self) -> None:
        if self._state is LifecycleState.FINALIZED:
            return
        try:
            if self._state is LifecycleState.ACTIVE:
                self.deactivate()
        finally:  # a device that failed to make its outputs safe still lets go of its port
            self._on_close()
            self._state = LifecycleState.FINALIZED

    def _on_configure(self) -> None: ...
    def _on_activate(self) -> None: ...
    def _on_deactivate(self) -> None: ...
    def _on_close(self) -> None: ...
