"""rooflander: land a PX4 multirotor on a pad on the roof of a moving car.

Implements Borowczyk et al., "Autonomous Landing of a Multirotor Micro Air Vehicle on a
High Velocity Ground Vehicle", IFAC 2017, with the improvements listed in docs/.
"""

__version__ = "0.1.0"
