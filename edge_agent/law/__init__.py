"""The TCL law — thermal model, switching laws, consensus, comfort — as pure numpy functions.

The same functions drive the population simulator, the networked agent and (translated once,
in ``firmware/lib/tclcore``) the firmware.
"""

from tclbase.schema.law import LawConfig, auto_lockout_s  # the law's one declaration, in the base package

from .comfort import ComfortAccumulator, apply_guard, excursion, guard_update
from .consensus import ImplicitConsensus, complete_graph_step, laplacian, spectral_gap
from .regulation import allocate, arc_offset_step, base_orbit, duty_limits, flexibility, orbit_deviation
from .state import TCLParams, TCLState, regulation_state, set_duty
from .switching import (
                        duty_bias,
                        hysteresis_switch,
                        kuramoto_rate,
                        locked_phase_rate,
                        order_parameter,
                        phase_switch,
                        slot_phase,
                        wrap_angle,
)
from .thermal import deadband, natural_cycle, rc_from_cycle, step_decay, temperature_step, time_constant
from .tick import (
                        da_tick,
                        da_tick_events,
                        hysteresis_tick,
                        hysteresis_tick_events,
                        kuramoto_tick,
)

__all__ = [
    "ComfortAccumulator", "apply_guard", "excursion", "guard_update",
    "ImplicitConsensus", "complete_graph_step", "laplacian", "spectral_gap",
    "duty_bias", "hysteresis_switch", "kuramoto_rate", "locked_phase_rate", "order_parameter",
    "phase_switch", "slot_phase", "wrap_angle",
    "deadband", "natural_cycle", "rc_from_cycle", "step_decay", "temperature_step", "time_constant",
    "LawConfig", "TCLParams", "TCLState", "auto_lockout_s", "da_tick", "da_tick_events", "hysteresis_tick",
    "hysteresis_tick_events", "kuramoto_tick", "regulation_state", "set_duty",
    "allocate", "arc_offset_step", "base_orbit", "duty_limits", "flexibility", "orbit_deviation",
]
