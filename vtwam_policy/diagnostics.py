"""Why a contact policy fails: its contact-force profile beside the expert's and the demonstrations'.

A policy can reach every part of a surface and still score nothing if it presses outside the task's force
band. :func:`force_profile` rolls a policy out and bins every control step by the tool's normal force
(``info["contact_force"]``, privileged, N): how many steps fall in each band, the mean commanded vertical
action there, and how far the controller's commanded TCP leads the measured one along z (the servo
"spring" that makes the force). Run on the expert, and read from a dataset with
:func:`dataset_force_profile`, the same bins show whether the policy left the states its demonstrations
cover.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import numpy as np

#: force bin edges [N]: free, light touch, the wiping band of WipeBoard (2-9 N), hard, very hard
FORCE_EDGES = (0.0, 0.1, 2.0, 9.0, 20.0, 40.0, float("inf"))


def _bin_label(low: float, high: float) -> str:
    return f"[{low:g}, {high:g}) N"


def summarise_force_steps(forces: np.ndarray, dz_actions: np.ndarray, leads_mm: np.ndarray | None = None) -> dict:
    """Per force bin: steps, share of steps, mean dz action (and mean z lead [mm] of the command, if given)."""
    forces, dz_actions = np.asarray(forces, float), np.asarray(dz_actions, float)
    if forces.shape != dz_actions.shape:
        raise ValueError(f"forces {forces.shape} and dz_actions {dz_actions.shape} must have the same shape")
    bins = {}
    for low, high in zip(FORCE_EDGES[:-1], FORCE_EDGES[1:], strict=True):
        inside = (forces >= low) & (forces < high)
        entry = {"steps": int(inside.sum()), "share": float(inside.mean()) if len(forces) else 0.0}
        if inside.any():
            entry["mean_dz_action"] = float(dz_actions[inside].mean())
            if leads_mm is not None:
                entry["mean_z_lead_mm"] = float(np.asarray(leads_mm, float)[inside].mean())
        bins[_bin_label(low, high)] = entry
    return bins


def force_profile(
    env, policy: Callable[[dict], np.ndarray], seeds: Iterable[int], reset_policy: Callable[[int], None] | None = None
) -> dict:
    """Roll ``policy`` (obs -> action) out from each seed on ``env`` (a VTWAM env, wrapped or not) and bin every
    step by its contact force. ``reset_policy(seed)`` is called after each reset (a chunk executor's reset).
    Returns the bins (:func:`summarise_force_steps`) plus per-episode scores and lengths."""
    forces, dz, leads, scores, lengths = [], [], [], [], []
    for seed in seeds:
        observation, info = env.reset(seed=int(seed))
        if reset_policy is not None:
            reset_policy(int(seed))
        steps = 0
        while True:
            action = policy(observation)
            observation, _, terminated, truncated, info = env.step(action)
            steps += 1
            controller = env.unwrapped.controller
            forces.append(float(info["contact_force"]))
            dz.append(float(action[2]))
            leads.append(1e3 * float(controller.target_pos[2] - observation["proprio"][2]))
            if terminated or truncated:
                break
        scores.append(float(info["score"]))
        lengths.append(steps)
    return {
        "bins": summarise_force_steps(np.array(forces), np.array(dz), np.array(leads)),
        "scores": scores,
        "lengths": lengths,
    }


APPROACH_TRACE_STEPS = (0, 8, 16, 32)  # control steps at which the lateral offset is reported
HOVER_MM = 20.0  # the descent is "near the face" once the tip is this far above the planned hole or lower


def insertion_approach_trace(
    env, policy: Callable[[dict], np.ndarray], seeds: Iterable[int], reset_policy: Callable[[int], None] | None = None,
    steps: int = 120,
) -> dict:
    """How an insertion policy gets over the hole: per seed, the tool tip's lateral offset from the planned
    hole [mm] at :data:`APPROACH_TRACE_STEPS`, the offset when the tip first comes within ``HOVER_MM`` of the
    hole's height, and the sideways command [mm] after the first executed chunk (steps
    ``DEFAULT_EXECUTE_STEPS`` on: what it does to correct once the first chunk has played); None where no trial
    got that far. Uses the privileged ``hole_planned_pos`` and ``tool_tip``."""
    from vtwam_gym.control import ControllerLimits
    from vtwam_policy.rollout import DEFAULT_EXECUTE_STEPS

    mm_per_unit = 1000.0 * ControllerLimits().max_delta_pos
    trials = []
    for seed in seeds:
        observation, _ = env.reset(seed=int(seed))
        if reset_policy is not None:
            reset_policy(int(seed))
        offsets, heights, sideways = [], [], []
        for _ in range(steps):
            state = env.unwrapped.privileged_state()
            offsets.append(1e3 * float(np.linalg.norm(state["hole_planned_pos"][:2] - state["tool_tip"][:2])))
            heights.append(1e3 * float(state["tool_tip"][2] - state["hole_planned_pos"][2]))
            action = policy(observation)
            sideways.append(float(np.linalg.norm(action[:2])) * mm_per_unit)
            observation, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                break
        near = next((i for i, height in enumerate(heights) if height <= HOVER_MM), None)
        trials.append({
            "seed": int(seed),
            "offset_mm": {str(t): round(offsets[t], 2) for t in APPROACH_TRACE_STEPS if t < len(offsets)},
            "offset_near_face_mm": None if near is None else round(offsets[near], 2),
            "step_near_face": near,
            "sideways_after_first_chunk_mm": round(float(np.sum(sideways[DEFAULT_EXECUTE_STEPS:])), 1),
        })
    near_face = [t["offset_near_face_mm"] for t in trials if t["offset_near_face_mm"] is not None]
    return {
        "trials": trials,
        "median_offset_mm": {str(t): _median_or_none([x["offset_mm"][str(t)] for x in trials
                                                      if str(t) in x["offset_mm"]])
                             for t in APPROACH_TRACE_STEPS},
        "median_offset_near_face_mm": _median_or_none(near_face),
        "reached_near_face": len(near_face),
        "median_sideways_after_first_chunk_mm": float(np.median([t["sideways_after_first_chunk_mm"]
                                                                 for t in trials])),
    }


def _median_or_none(values: list[float]) -> float | None:
    """The median, or None (valid JSON, unlike NaN) when there is nothing to take it of."""
    return float(np.median(values)) if values else None


def dataset_force_profile(dataset) -> dict:
    """The same bins over every stored step of a :class:`~vtwam_policy.data.DemoDataset`: the force after each
    action (``contact_force`` of the next frame) against that action's dz."""
    forces, dz = [], []
    for index in range(dataset.num_episodes):
        episode = dataset.episode(index)
        forces.append(episode["contact_force"].numpy()[1:])
        dz.append(episode["action"].numpy()[:-1, 2])
    return {"bins": summarise_force_steps(np.concatenate(forces), np.concatenate(dz))}


def tactile_load_fidelity(model, dataset, episodes: int = 10) -> dict:
    """Does the frozen tactile tokenizer keep the load a held tool feels? On the first ``episodes`` episodes of
    ``dataset``, the axial load (``vtwam_gym.experts.axial_load``: the pads' shear along the fingers, what the
    experts regulate on; tared on each episode's first frame) of the stored tactile frames and of their
    encode-decode reconstruction by ``model``, against the true contact force. Returns the correlations with
    the force and the reconstruction's mean absolute error [N] per force bin."""
    import torch

    from vtwam_gym.experts import axial_load
    from vtwam_gym.sensors.xense import XenseConfig

    if model.tactile_vae is None:
        raise ValueError(f"variant {model.config.variant!r} has no tactile tokenizer")
    stiffness = XenseConfig().taxel_shear_stiffness
    original, reconstructed, forces = [], [], []
    for index in range(min(episodes, dataset.num_episodes)):
        frames = dataset.episode(index)["tactile"]
        with torch.no_grad():
            decoded = model.decode_tactile(model.encode_tactile(frames[:, None]), 1)[:, 0].numpy()
        loads = np.array([axial_load(frame, stiffness) for frame in frames.numpy()])
        decoded_loads = np.array([axial_load(frame, stiffness) for frame in decoded])
        original.append(loads - loads[0])
        reconstructed.append(decoded_loads - decoded_loads[0])
        forces.append(dataset.episode(index)["contact_force"].numpy())
    original, reconstructed, forces = map(np.concatenate, (original, reconstructed, forces))
    errors = {}
    for low, high in zip(FORCE_EDGES[:-1], FORCE_EDGES[1:], strict=True):
        inside = (forces >= low) & (forces < high)
        if inside.any():
            errors[_bin_label(low, high)] = float(np.abs(original[inside] - reconstructed[inside]).mean())
    return {
        "frames": int(len(forces)),
        "correlation_with_force": {
            "original": float(np.corrcoef(original, forces)[0, 1]),
            "reconstructed": float(np.corrcoef(reconstructed, forces)[0, 1]),
        },
        "reconstruction_abs_error_n": errors,
    }


def chunk_xy_displacement_mm(actions) -> np.ndarray:
    """The commanded xy displacement [mm] of an action chunk (S, 7) in [-1, 1] (torch or numpy): its x and y
    actions summed, times the controller's largest step (5 mm)."""
    from vtwam_gym.control import ControllerLimits

    return np.asarray(actions[:, :2]).sum(0) * 1000.0 * ControllerLimits().max_delta_pos


def mean_action_loss(model, dataset, window_ids, seed: int = 1, batch_size: int = 64) -> float:
    """``loss_a`` averaged over the windows ``window_ids`` (LongTensor), in batches of ``batch_size``, every batch
    at the same fixed flow times and noise (``seed``), without gradients."""
    import torch

    total = 0.0
    for batch in window_ids.split(batch_size):
        with torch.no_grad():
            loss = model.loss(dataset.windows(batch), generator=torch.Generator().manual_seed(seed))
        total += float(loss["loss_a"]) * len(batch)
    return total / max(1, len(window_ids))


def first_chunk_localisation(model, dataset, episodes: int = 25, horizon: int | None = None, seed: int = 0) -> dict:
    """Does the policy read *where* things are from the image? For every ``dataset.num_episodes // episodes``-th
    demonstration, the policy's first action chunk (visual-cache mode, from the episode's first observation)
    against the expert's first actions, as the commanded xy displacement over the chunk [mm] (action xy × the
    controller's 5 mm per step). Also the same prediction with the wrist image of another episode swapped in
    (same proprio and touch): a policy that localises from the image follows the image it is given.

    Returns per axis (x, y): the spread (std over episodes) of the demonstrations' and the policy's
    displacement, the correlation of the policy's with the demonstrations', and that correlation with the
    swapped image; plus the median error |policy - demonstration| [mm]."""
    import torch

    from vtwam_policy.rollout import observation_to_tensordict
    from vtwam_policy.tokenizers import tokenize_instruction

    config = model.config
    horizon = horizon or config.action_horizon
    tokens = tokenize_instruction(dataset.metadata["instruction"], config.instruction_length, config.instruction_vocab)
    picks = list(range(0, dataset.num_episodes, max(1, dataset.num_episodes // episodes)))[:episodes]
    rows: dict[str, list] = {"demonstration": [], "policy": [], "policy_swapped_image": []}
    for number, index in enumerate(picks):
        steps = dataset.episode(index)
        other = dataset.episode(picks[(number + len(picks) // 2) % len(picks)])
        observation = {key: steps[key][0].numpy() for key in ("wrist_rgb", "tactile", "proprio")}
        swapped = dict(observation, wrist_rgb=other["wrist_rgb"][0].numpy())
        for name, inputs in (("policy", observation), ("policy_swapped_image", swapped)):
            with torch.no_grad():
                chunk = model.predict_action_chunk(
                    observation_to_tensordict(inputs, tokens, "cpu"), generator=torch.Generator().manual_seed(seed)
                )
            rows[name].append(chunk_xy_displacement_mm(chunk["action"][0, :horizon]))
        rows["demonstration"].append(chunk_xy_displacement_mm(steps["action"][:horizon]))
    demo, policy, swapped = (np.array(rows[k]) for k in ("demonstration", "policy", "policy_swapped_image"))
    report = {
        "episodes": picks,
        "horizon": horizon,
        "median_error_mm": float(np.median(np.linalg.norm(policy - demo, axis=1))),
    }
    for axis, name in enumerate("xy"):
        report[name] = {
            "demonstration_std_mm": float(demo[:, axis].std()),
            "policy_std_mm": float(policy[:, axis].std()),
            "correlation": _correlation(policy[:, axis], demo[:, axis]),
            "correlation_swapped_image": _correlation(swapped[:, axis], demo[:, axis]),
        }
    return report


def action_loss_by_phase(model, dataset, first_steps: int = 8, windows: int = 800, seed: int = 0) -> dict:
    """Does the policy fit the start of its demonstrations as well as the rest? The action flow-matching loss
    (``loss_a``, fixed flow times and noise) on up to ``windows`` windows starting in each episode's first
    ``first_steps`` steps (where an insertion expert moves to the socket) against as many drawn from the rest.
    Returns ``{"start": {"windows", "loss_a"}, "rest": {...}, "first_steps"}``."""
    import torch

    starts = dataset.window_index()[:, 1]
    generator = torch.Generator().manual_seed(seed)
    report: dict = {"first_steps": first_steps}
    for name, chosen in (("start", starts < first_steps), ("rest", starts >= first_steps)):
        ids = torch.nonzero(chosen).flatten()
        ids = ids[torch.randperm(len(ids), generator=generator)[:windows]]
        report[name] = {"windows": int(len(ids)), "loss_a": mean_action_loss(model, dataset, ids, seed + 1)}
    return report


def anchor_linear_probe(
    model, dataset, steps: Iterable[int] = range(0, 60, 4), folds: int = 5, ridge: float = 0.01
) -> dict:
    """Is where the expert goes next *in* the anchor frame's latents, for a linear reader? The expert's commanded
    xy displacement over the next action chunk [mm] against the model's visual tokens of the frame at each of
    ``steps`` of every demonstration, by ridge regression on centred features (weight ``ridge``, relative to the
    features' mean variance),
    cross-validated over ``folds`` groups of whole episodes (no episode in both sides of a fold).

    Returns per axis (x, y) the held-out R² over all those frames and over the first frames only, plus the
    spread of the targets. A high R² beside a policy whose first chunk does not follow the image
    (:func:`first_chunk_localisation`) says the tokenizer keeps the information and the policy fails to read it."""
    from vtwam_policy.stats import r_squared
    from vtwam_policy.visual_target import held_out_predictions, visual_features

    horizon = model.config.action_horizon
    features, targets, groups, first = [], [], [], []
    for index in range(dataset.num_episodes):
        episode = dataset.episode(index)
        actions = episode["action"]
        picked = [step for step in steps if step + horizon <= actions.shape[0]]
        if not picked:
            continue
        features.append(visual_features(model, episode["wrist_rgb"][picked]))
        targets += [chunk_xy_displacement_mm(actions[step : step + horizon]) for step in picked]
        groups += [index % folds] * len(picked)
        first += [step == picked[0] for step in picked]
    x, y = np.concatenate(features), np.array(targets, dtype=np.float64)
    first = np.array(first)
    predicted = held_out_predictions(x, y, np.array(groups), ridge)
    report = {"frames": int(len(y)), "episodes": int(dataset.num_episodes), "steps": list(steps), "ridge": ridge}
    for axis, name in enumerate("xy"):
        report[name] = {
            "target_std_mm": float(y[:, axis].std()),
            "r2": r_squared(predicted[:, axis], y[:, axis]),
            "r2_first_frames": r_squared(predicted[first, axis], y[first, axis]),
        }
    return report


def _correlation(a: np.ndarray, b: np.ndarray) -> float | None:
    """Pearson correlation, None where either side does not vary (nothing to follow, or nothing followed)."""
    if a.std() < 1e-9 or b.std() < 1e-9:
        return None
    return float(np.corrcoef(a, b)[0, 1])
