"""Pick and place: above a point, straight down, up, to the second point, home; Ctrl-C stops the arm.

Run it against a running stack (`armctl up --sim`); $ARMCTL_CONNECT names another router.
"""

import math

import armctl

PITCH = math.radians(-60)  # the tool points down and forward
with armctl.connect() as arm:
    for x, y in ((0.12, 0.12), (-0.12, 0.12)):  # m, in the base frame
        arm.move_to(x, y, 0.08, PITCH).wait()
        print("above", arm.state())
        arm.move_to(x, y, 0.04, PITCH, line=True).wait()
        print("down ", arm.state())
        arm.move_to(x, y, 0.08, PITCH, line=True).wait()
    arm.home().wait()
    print("home ", arm.state())
