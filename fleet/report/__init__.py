"""What people read: terminal tables (rich) and figures (matplotlib) of the reports the
tools compute.

May import `fleet.analysis`, `fleet.config` and `fleet.errors`.
"""
