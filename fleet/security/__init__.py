"""Who may join the fleet: the fleet CA and robot certificates, and the Zenoh access
control generated from fleet.toml.

May import `fleet.config` and `fleet.errors`.
"""
