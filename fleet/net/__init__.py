"""The fleet's wire: the Bus over a Zenoh session, the State/diag/survey messages and
their key expressions, clock sync between robots, the link survey, the router.

May import `fleet.security`, `fleet.analysis`, `fleet.config`, `fleet.errors`.
"""
