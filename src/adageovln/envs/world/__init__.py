"""The built-in procedural world: houses, renderer, navigation, episodes, oracle, top-down maps.

Entry points: `WorldEnv` (env.py), `generate_house` (generator.py), `build_world` (build.py),
`PathFollower` / `rollout` (oracle.py), `topdown_map` (topdown.py).
"""
