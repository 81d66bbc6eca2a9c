"""Meta-World task lists (splits), instructions and task variants.

Splits are Meta-World's own benchmark lists (``metaworld.ML10`` / ``metaworld.MT10`` of
metaworld 3.1.1), plus the smaller lists the CPU-sized zima runs use:

- ``ml10-train`` — ML10's 10 meta-training environments;
- ``ml10-test`` — ML10's 5 held-out meta-test environments (never in any training set here);
- ``mt10`` — MT10's 10 environments;
- ``train5`` — 5 of the ML10 training environments (a quicker run; the measured zima run
  trains on all of ``ml10-train``, see the README's Meta-World section);
- ``smoke`` — one environment, for CI.

A *variant* is one of the 50 goal/object-position parametrisations Meta-World's
``MT1(env, seed)`` benchmark draws for an environment. Demonstrations use variants
``[0, n)``; evaluation uses variants from ``EVAL_VARIANT_START`` on, so even on a training
environment the evaluated goal and object positions were never demonstrated.
"""

ML10_TRAIN = [
    "reach-v3", "push-v3", "pick-place-v3", "door-open-v3", "drawer-close-v3",
    "button-press-topdown-v3", "peg-insert-side-v3", "window-open-v3", "sweep-v3", "basketball-v3",
]
ML10_TEST = ["drawer-open-v3", "door-close-v3", "shelf-place-v3", "sweep-into-v3", "lever-pull-v3"]
MT10 = [
    "reach-v3", "push-v3", "pick-place-v3", "door-open-v3", "drawer-open-v3",
    "drawer-close-v3", "button-press-topdown-v3", "peg-insert-side-v3", "window-open-v3", "window-close-v3",
]
TRAIN5 = ["reach-v3", "push-v3", "pick-place-v3", "drawer-close-v3", "button-press-topdown-v3"]

SPLITS = {
    "ml10-train": ML10_TRAIN,
    "ml10-test": ML10_TEST,
    "mt10": MT10,
    "train5": TRAIN5,
    "smoke": ["reach-v3"],
}

# First variant index used for evaluation episodes (demonstrations use 0..n-1, n <= 25).
EVAL_VARIANT_START = 25
VARIANTS_PER_ENV = 50

# One instruction per environment (what the policy is prompted with and what the demos carry).
INSTRUCTIONS = {
    "reach-v3": "reach the goal position",
    "push-v3": "push the puck to the goal",
    "pick-place-v3": "pick up the puck and place it at the goal",
    "door-open-v3": "open the door",
    "door-close-v3": "close the door",
    "drawer-open-v3": "open the drawer",
    "drawer-close-v3": "close the drawer",
    "button-press-topdown-v3": "press the button from the top",
    "peg-insert-side-v3": "insert the peg into the hole from the side",
    "window-open-v3": "slide the window open",
    "window-close-v3": "slide the window closed",
    "sweep-v3": "sweep the puck off the table",
    "sweep-into-v3": "sweep the puck into the hole",
    "basketball-v3": "dunk the basketball into the hoop",
    "shelf-place-v3": "place the puck on the shelf",
    "lever-pull-v3": "pull the lever up",
}


def instruction(env_name):
    """The instruction text of an environment (a readable fallback for unlisted ones)."""
    if env_name in INSTRUCTIONS:
        return INSTRUCTIONS[env_name]
    base = env_name.rsplit("-v", 1)[0]
    return base.replace("-", " ")


def resolve(spec):
    """Task list from a comma-separated mix of split names and environment names."""
    import metaworld  # noqa: F401  (imported lazily: listing splits needs no MuJoCo)
    from metaworld.policies import ENV_POLICY_MAP

    out = []
    for item in [s.strip() for s in spec.split(",") if s.strip()]:
        names = SPLITS.get(item, [item])
        for n in names:
            if n not in ENV_POLICY_MAP:
                known = ", ".join(sorted(SPLITS))
                raise SystemExit(f"zima_metaworld: unknown task or split '{n}' (splits: {known}; "
                                 f"tasks: any Meta-World v3 environment name, e.g. reach-v3)")
            if n not in out:
                out.append(n)
    if not out:
        raise SystemExit("zima_metaworld: the task list is empty")
    return out
