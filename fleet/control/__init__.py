"""One robot's control step: the consensus law, the limits and guards, the position
estimator and the wheel kinematics, as pure code a tick at a time.

May import `fleet.config` and `fleet.errors` only: no threads, no Zenoh, no serial ports.
"""
