"""The fleet.toml boundary: its models (.model), reading and error translation (.load,
.translate) and writing (.write); every key is in docs/reference.md. Of the fleet's own
modules this package imports only fleet.errors."""

from fleet.config.load import config_from_dict, load_config, parse_config
from fleet.config.model import (
    IDENTITY_PLACEHOLDER,
    SIM_DEVICE,
    Anchor,
    DirectedLink,
    FleetConfig,
    FleetSection,
    Gains,
    Link,
    Robot,
    SafetySection,
    Security,
    SurveySection,
    UwbSection,
    ZenohSection,
)
from fleet.config.write import to_toml

__all__ = [
    "IDENTITY_PLACEHOLDER",
    "SIM_DEVICE",
    "Anchor",
    "DirectedLink",
    "FleetConfig",
    "FleetSection",
    "Gains",
    "Link",
    "Robot",
    "SafetySection",
    "Security",
    "SurveySection",
    "UwbSection",
    "ZenohSection",
    "config_from_dict",
    "load_config",
    "parse_config",
    "to_toml",
]
