"""The classical baseline the paper compares against: LiDAR Monte Carlo localisation on a metric map.

An AMCL-style particle filter on a likelihood field localises the robot on an occupancy grid of
the *unchanged* site; A* plans on the inflated grid, pure pursuit follows the plan, and the
commands pass the same protective-field guard and ``SafetyInterlock`` as roomnav's, through the
same drivers, in the same simulator. docs/baseline.md has the parameters, the tuning and the
numbers.

    occupancy.py   the map: occupancy grid of the base scene, distance field
    likelihood.py  the likelihood field sensor model, beam subsampling
    particles.py   the particle filter (odometry motion model, low-variance resampling), Localiser
    planner.py     A* on the inflated grid, the obstacle layer (what the map lacks)
    follower.py    pure pursuit and the goal rule
    control.py     one control cycle: localise, plan, follow, guard
    mission.py     a whole mission in the simulator, lock-step: ``run_baseline_mission``
"""
