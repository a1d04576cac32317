"""Simulators behind one observation contract, task suites, and scripted demonstrations.

    base.py           EnvConfig, the observation contract, SimulatorUnavailableError
    registry.py       make_env: a task's backend builds its adapter (lazily imported)
    metaworld_env.py  MetaWorld v3 gymnasium adapter (fast oriented rendering, scripted experts)
    robosuite_base.py what the robosuite adapters share; libero_env.py (needs libero + assets),
                      robocasa_env.py (needs robocasa + assets)
    random_layouts.py frames of seeded random layouts along noisy expert trajectories
    suites.py         MW-24 (the paper's seven categories), its contact-sensitive subset, mw-cpu,
                      mw-50, robocasa-24, libero-10; task-name validation
    layouts.py        seeded layouts, training and evaluation seeds disjoint by construction
    render.py         the fast MuJoCo camera renderer and the camera model (project_points)
    demos.py          scripted-expert demonstrations -> robomimic HDF5 (`robot-dift demos`: cli.py)

Nothing heavy is imported here: importing a submodule pulls in only what it needs.
"""
