"""Who may join the fleet: the fleet CA and robot certificates, the Zenoh access control
generated from fleet.toml, and the TLS / user-password part of a session's config.

May import `fleet.config` and `fleet.errors`.
"""
