"""Break each core mechanism on purpose and check that a test goes red.

    python tests/mutations.py            # every mutation (about 150: hours on 2 cores)
    python tests/mutations.py whitening  # the ones whose name contains "whitening"

Each mutation replaces one source snippet in a temporary copy of the repository and runs
there the tests that should catch it: the working tree is never changed, so editing while
it runs is safe. A mutation that leaves its tests green is a gap in the suite: the
script lists those and exits 1. (Not collected by pytest: the name has no ``test_``.)
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: name -> (file, original snippet, mutated snippet, pytest selectors)
MUTATIONS: dict[str, tuple[str, str, str, list[str]]] = {
    "latent noise response is zero": (
        "cadiff_torchrl/modules/latent_noise.py",
        "return encoder(window + bump) - encoder(window)",
        "return 0.0 * (encoder(window + bump) - encoder(window))",
        ["tests/test_latent_noise.py"],
    ),
    "padding rows perturbed": (
        "cadiff_torchrl/modules/latent_noise.py",
        "bump[..., :obs_dim] = noise * obs_noise_std * valid",
        "bump[..., :obs_dim] = noise * obs_noise_std",
        ["tests/test_latent_noise.py"],
    ),
    "whitening never set": (
        "cadiff_torchrl/frontend.py",
        "theta.set_whitening(w, w_inv)",
        "pass",
        [
            "tests/test_recipe.py::test_before_update_sets_theta_delta_and_whitening_from_the_latent_noise"
        ],
    ),
    "delta not re-estimated": (
        "cadiff_torchrl/frontend.py",
        "theta.set_delta(sched.delta_for_std(min(std, sched.noise_to_signal(sched.num_steps))))",
        "pass",
        [
            "tests/test_recipe.py::test_before_update_sets_theta_delta_and_whitening_from_the_latent_noise"
        ],
    ),
    "term A ignores delta": (
        "cadiff_torchrl/objectives/adm.py",
        "return min(self.denoiser.delta + 1, self.denoiser.schedule.num_steps)",
        "return 1",
        ["tests/test_adm_loss.py"],
    ),
    "W2 drops the std term": (
        "cadiff_torchrl/objectives/bisimulation.py",
        "return diagonal_gaussian_w2(*_summary(first), *_summary(second))",
        "return diagonal_gaussian_w2(_summary(first)[0], 0 * _summary(first)[1], "
        "_summary(second)[0], 0 * _summary(second)[1])",
        ["tests/test_bisimulation_loss.py"],
    ),
    "pairwise target drops the reward": (
        "cadiff_torchrl/objectives/bisimulation.py",
        "return self.c_r * (reward - reward[perm]).abs().squeeze(-1) + self.c_s * w2",
        "return self.c_s * w2",
        ["tests/test_bisimulation_loss.py"],
    ),
    "pairwise metric pulls every pair together": (
        "cadiff_torchrl/objectives/bisimulation.py",
        '"loss_bisim_pairwise": (distance - target).pow(2).mean(),',
        '"loss_bisim_pairwise": distance.pow(2).mean(),',
        ["-m", "slow", "tests/test_recipe.py::test_pairwise_form_alone_keeps_the_encoder_spread"],
    ),
    "conditional samples ignore the guidance": (
        "cadiff_torchrl/objectives/diffusion_bisimulation.py",
        "guidance = torch.cat([state, action.to(state.dtype)], dim=-1).unsqueeze(-2)",
        "guidance = torch.cat([0 * state, action.to(state.dtype)], dim=-1).unsqueeze(-2)",
        ["tests/test_bisimulation_loss.py"],
    ),
    "DDIM ignores the x0 projection": (
        "cadiff_torchrl/diffusion/samplers.py",
        "            if project_x0 is not None:\n                x0 = project_x0(x0)",
        "            if False:\n                x0 = project_x0(x0)",
        ["tests/test_samplers.py", "tests/test_bisimulation_loss.py"],
    ),
    "zeta_grad=bisim leaves the critic on zeta": (
        "cadiff_torchrl/frontend.py",
        "            rl_state = rl_state.detach()\n",
        "            pass\n",
        ["tests/test_gradient_table.py::test_each_loss_reaches_exactly_its_table_parameters"],
    ),
    "paper bisimulation prediction detached": (
        "cadiff_torchrl/frontend.py",
        "zeta_t = s_tilde_t if self.bisim_trains_zeta else s_tilde_t.detach()",
        "zeta_t = s_tilde_t.detach()",
        ["tests/test_gradient_table.py::test_each_loss_reaches_exactly_its_table_parameters"],
    ),
    "evaluation compares the perturbed latent with itself": (
        "recipes/diagnostics.py",
        'add("hat", (s_hat - z_clean).pow(2).sum())',
        'add("hat", (s_tilde - z_clean).pow(2).sum())',
        [
            "tests/test_recipe.py::test_evaluation_diagnostics_measure_denoising_against_the_clean_copies"
        ],
    ),
    "evaluation reports the perturbed return as the clean one": (
        "recipes/sac_cadiff.py",
        'clean.append(float(td[keys.NEXT, "episode_reward_clean"][-1].sum()))',
        'clean.append(float(td[keys.NEXT, "episode_reward"][-1].sum()))',
        ["tests/test_evaluate.py"],
    ),
    "CarryForward writes zeros": (
        "cadiff_torchrl/envs/carry.py",
        "next_tensordict.set(self.out_keys[0], value)\n",
        "next_tensordict.set(self.out_keys[0], self._zeros(next_tensordict))\n",
        ["tests/test_carry.py"],
    ),
    "storable keeps the clean copies": (
        "cadiff_torchrl/replay.py",
        "for k in EPHEMERAL_KEYS], *clean]",
        "for k in EPHEMERAL_KEYS]]",
        ["tests/test_carry.py"],
    ),
    "update ignores the stored prev_state_denoised": (
        "cadiff_torchrl/frontend.py",
        "entries.update({k: td.get(k).to(state.dtype) for k in self.theta.in_keys[1:]})",
        "entries.update({k: 0 * td.get(k).to(state.dtype) for k in self.theta.in_keys[1:]})",
        ["tests/test_carry.py"],
    ),
    "recurrent encoder ignores resets": (
        "cadiff_torchrl/modules/recurrent_encoder.py",
        "if not bool(is_init[:, 1:].any()):",
        "if True:",
        ["tests/test_recurrent_encoder.py"],
    ),
    "recurrent state not carried": (
        "cadiff_torchrl/modules/recurrent_encoder.py",
        "CarryForward(state_out, state_in, shape=(hidden,))",
        'CarryForward("not_written", state_in, shape=(hidden,))',
        ["tests/test_recurrent_encoder.py"],
    ),
    "the recurrent encoder's prev_action is not carried": (
        "cadiff_torchrl/acting.py",
        "if reads_prev_action or theta_reads_prev_action:",
        "if theta_reads_prev_action:",
        ["tests/test_recurrent_encoder.py"],
    ),
    "next latent reads o_t": (
        "cadiff_torchrl/modules/recurrent_encoder.py",
        "rows.get((keys.NEXT, self.in_keys[0])), rows.get(keys.ACTION), h_t",
        "rows.get(self.in_keys[0]), rows.get(keys.ACTION), h_t",
        ["tests/test_recurrent_encoder.py"],
    ),
    "the actor's own encoder gets no actor gradient": (
        "cadiff_torchrl/frontend.py",
        "= actor_t, actor_next",
        "= actor_t.detach(), actor_next",
        ["tests/test_gradient_table.py -k separate"],
    ),
    "the actor loss leaves out the actor's own encoder": (
        "cadiff_torchrl/objectives/cadiff.py",
        "params = [p for name, ps in groups if name in row for p in ps]",
        'params = [p for name, ps in groups if name in row - {"actor_encoder"} for p in ps]',
        ["tests/test_gradient_table.py -k separate"],
    ),
    "a pomdp-baselines id maps to the wrong mask": (
        "cadiff_torchrl/envs/suites.py",
        '-v0": (bullet, kind) for short',
        '-v0": (bullet, "P") for short',
        ["tests/test_suites.py"],
    ),
    "a POPGym id is looked up without importing the suite": (
        "cadiff_torchrl/envs/suites.py",
        "                importlib.import_module(module)",
        "                pass",
        ["tests/test_suites.py -k popgym"],
    ),
    "the tables merge the control's options into one row": (
        "recipes/runs.py",
        '        extra.append("separate")',
        "        pass",
        ["tests/test_tables.py"],
    ),
    "the window encoder's next latent reads the window at t": (
        "cadiff_torchrl/modules/encoder.py",
        "s_next = self.module(batch.get((keys.NEXT, window)))",
        "s_next = self.module(batch.get(window))",
        ["tests/test_encoder.py"],
    ),
    "the burn-in gap is never measured": (
        "cadiff_torchrl/modules/recurrent_encoder.py",
        "        if observation.shape[0] <= self.burn_in:\n            return None",
        "        if True:\n            return None",
        ["tests/test_recipe.py -k evaluation_diagnostics"],
    ),
    "an int check ignores its upper bound": (
        "cadiff_torchrl/_utils.py",
        "        or (high is not None and value > high)\n",
        "",
        ["tests/test_schedule.py", "tests/test_denoiser.py"],
    ),
    "the noise kernel ignores the scale": (
        "cadiff_torchrl/envs/kernels.py",
        "return torch.addcmul(value, scale, eps)",
        "return value + eps",
        ["tests/test_transforms.py", "tests/test_factory.py"],
    ),
    "block sampler crosses the write cursor": (
        "cadiff_torchrl/replay.py",
        "oldest = (self._cursor + 1) % steps",
        "oldest = 0",
        ["tests/test_recurrent_encoder.py"],
    ),
    "recurrent latent-noise response is zero": (
        "cadiff_torchrl/modules/recurrent_encoder.py",
        "response = self._targets(bumped)[0]",
        "response = self._targets(batch)[0]",
        [
            "tests/test_recipe.py::test_before_update_sets_theta_delta_and_whitening_from_the_latent_noise"
        ],
    ),
    "shared guidance drops its input projection": (
        "cadiff_torchrl/modules/score_networks.py",
        "h = F.linear(x, w_x) + F.linear(guidance, w_g, self.in_proj.bias)",
        "h = F.linear(x, w_x) + self.in_proj.bias",
        ["tests/test_networks.py"],
    ),
    "the replay batch is never checked": (
        "cadiff_torchrl/_utils.py",
        "    if floats and _CHECKING.get():",
        "    if False:",
        [
            "tests/test_frontend.py",
            "tests/test_recipe.py::test_training_stops_on_a_non_finite_loss_or_batch",
        ],
    ),
    "theta's delta read from a stale cache": (
        "cadiff_torchrl/modules/denoiser.py",
        'if getattr(self, "_delta_cache", (None, 0))[0] != version:',
        'if not hasattr(self, "_delta_cache"):',
        [
            "tests/test_denoiser.py",
            "tests/test_recipe.py::test_before_update_sets_theta_delta_and_whitening_from_the_latent_noise",
        ],
    ),
    "tweedie reads no score": (
        "cadiff_torchrl/diffusion/samplers.py",
        "x0 = (x_delta - scale * eps) / math.sqrt(abar[delta])",
        "x0 = x_delta / math.sqrt(abar[delta])",
        ["tests/test_samplers.py", "tests/test_denoiser.py"],
    ),
    "tweedie ignores score_offset": (
        "cadiff_torchrl/modules/denoiser.py",
        "return min(self.delta + self.score_offset, self.schedule.num_steps)",
        "return self.delta",
        ["tests/test_denoiser.py"],
    ),
    "term_a_weight ignored": (
        "cadiff_torchrl/objectives/adm.py",
        "loss = self.term_a_weight * term_a + term_b",
        "loss = term_a + term_b",
        ["tests/test_adm_loss.py"],
    ),
    "generation end_step ignored": (
        "cadiff_torchrl/diffusion/samplers.py",
        "            if k_prev == end_step > 0:\n                return x0\n",
        "",
        ["tests/test_samplers.py", "tests/test_denoiser.py"],
    ),
    "actor loss trains the encoder": (
        "cadiff_torchrl/objectives/cadiff.py",
        'ACTOR_LOSSES = ("loss_actor",)',
        "ACTOR_LOSSES = ()",
        ["tests/test_gradient_table.py::test_each_loss_reaches_exactly_its_table_parameters"],
    ),
    "CarryForward source not declared a state (ParallelEnv does not ship it)": (
        "cadiff_torchrl/envs/carry.py",
        "state_spec[self.in_keys[0]] = self._spec(input_spec)",
        "pass",
        ["tests/test_transform_checklist.py -k by_hand"],
    ),
    "forked processes keep an inherited unseeded stream": (
        "cadiff_torchrl/envs/seeding.py",
        "if self._generator is None or (not self._seeded and self._pid != os.getpid()):",
        "if self._generator is None:",
        ["tests/test_seeding.py"],
    ),
    "set_seed does not reach the transforms": (
        "cadiff_torchrl/envs/seeding.py",
        "        seed_transforms(self, seed)\n        return next_seed",
        "        return next_seed",
        ["tests/test_seeding.py"],
    ),
    "make_env workers share one seed": (
        "cadiff_torchrl/envs/factory.py",
        "workers = [functools.partial(factory, seed=s) for s in seeds]",
        "workers = [functools.partial(factory, seed=seed) for s in seeds]",
        ["tests/test_seeding.py", "tests/test_factory.py"],
    ),
    "a loaded state dict leaves the transform as built": (
        "cadiff_torchrl/envs/kernels.py",
        "            self._reconfigure(loaded)\n",
        "            pass\n",
        ["tests/test_transform_checklist.py -k state_dict"],
    ),
    "dropout keeps a box that excludes 0": (
        "cadiff_torchrl/envs/dropout.py",
        "observation_spec[key] = _with_zero(observation_spec[key])",
        "pass",
        ["tests/test_transform_checklist.py -k zero"],
    ),
    "stored data: only the root is transformed": (
        "cadiff_torchrl/envs/kernels.py",
        'found = [k for k in (key, unravel_key(("next", key))) if k in td.keys(True, True)]',
        "found = [k for k in (key,) if k in td.keys(True, True)]",
        ["tests/test_transform_checklist.py"],
    ),
    "fused perturbation drops the reward noise": (
        "cadiff_torchrl/envs/perturbation.py",
        "            td.set(key, self._noise(reward, self.reward_std))\n",
        "            pass\n",
        ["tests/test_factory.py"],
    ),
    "construction seeds the noise like set_seed": (
        "cadiff_torchrl/envs/factory.py",
        "seed_transforms(env, derive_seed(seed, _BUILD_STREAM))",
        "seed_transforms(env, seed)",
        ["tests/test_seeding.py"],
    ),
    # diagnostics that can fail, the paper's weights, what the RL path reads
    "sample diagnostic compares the data with itself": (
        "cadiff_torchrl/metrics/nearest_neighbour.py",
        "sample_distance = torch.cdist(samples[1::2], reference)",
        "sample_distance = torch.cdist(held_out, reference)",
        ["tests/test_diagnostics.py"],
    ),
    "score error read at delta, not where the sampler reads": (
        "recipes/diagnostics.py",
        "    step = theta.read_step\n",
        "    step = theta.delta\n",
        ["tests/test_diagnostics.py"],
    ),
    "low-step error stops at k*": (
        "cadiff_torchrl/objectives/adm.py",
        "low = (k <= self.denoiser.read_step)",
        "low = (k <= self.denoiser.start_step)",
        ["tests/test_diagnostics.py"],
    ),
    "paper bisimulation weighted by c/2 again": (
        "cadiff_torchrl/objectives/bisimulation.py",
        'out[f"loss_bisim_{name}"] = weight * w2.mean()',
        'out[f"loss_bisim_{name}"] = 0.5 * weight * w2.mean()',
        ["tests/test_bisimulation_loss.py"],
    ),
    "theta on the latent on the RL path by default": (
        "recipes/variants.py",
        '    "state_on_path": False,\n}',
        '    "state_on_path": True,\n}',
        ["tests/test_settings.py::test_denoisers_on_the_latent_train_but_stay_off_the_rl_path"],
    ),
    "the default cadiff's theta back on the latent": (
        "recipes/variants.py",
        'space = given.get("state_space", "observation" if cfg.variant == "cadiff" else "latent")',
        'space = given.get("state_space", "latent")',
        ["tests/test_settings.py::test_the_default_cadiff_is_the_gated_kalman_step_before_zeta"],
    ),
    "the default cadiff keeps the paper bisimulation beside theta on the observation": (
        "recipes/variants.py",
        "            bisim = None  # the paper form samples latents",
        "            pass  # the paper form samples latents",
        ["tests/test_settings.py::test_the_default_cadiff_is_the_gated_kalman_step_before_zeta"],
    ),
    "a config saved before theta's options loads as today's default": (
        "recipes/config.py",
        '            OmegaConf.update(saved, f"adm.{name}", before, merge=True)',
        "            pass",
        ["tests/test_settings.py::test_a_config_saved_before_theta_s_options_loads_as_it_ran"],
    ),
    "a paper run saved before theta's options is not the paper's method": (
        "recipes/runs.py",
        'absent = THETA_OPTIONS_BEFORE.get(name, "<absent>") if group == "adm" else "<absent>"',
        'absent = "<absent>"',
        [
            "tests/test_campaign_results.py::"
            "test_the_results_section_is_the_tables_output_once_tier_1_is_complete"
        ],
    ),
    "critic reads phi's reward off the path": (
        "cadiff_torchrl/frontend.py",
        "keys.REWARD: r_hat if self.reward_on_path else reward,",
        "keys.REWARD: r_hat,",
        ["tests/test_settings.py::test_denoisers_on_the_latent_train_but_stay_off_the_rl_path"],
    ),
    "a fixed delta is re-estimated anyway": (
        "cadiff_torchrl/frontend.py",
        "        if self.estimate_delta:\n",
        "        if True:\n",
        ["tests/test_settings.py::test_delta_and_whitening_are_separate_options"],
    ),
    "the env's own noise is not declared to the denoisers": (
        "recipes/settings.py",
        "return math.hypot(env.obs_noise, env.own_obs_noise), math.hypot(",
        "return math.hypot(env.obs_noise, 0.0 * env.own_obs_noise), math.hypot(",
        ["tests/test_settings.py::test_a_run_with_nothing_to_denoise_says_so_at_start"],
    ),
    "the DDIM latent ratio reuses the configured sampler": (
        "recipes/diagnostics.py",
        's_ddim = agent.theta.denoise(s_tilde, guidance, sampler="ddim")',
        "s_ddim = agent.theta.denoise(s_tilde, guidance)",
        [
            "tests/test_recipe.py::test_evaluation_diagnostics_measure_denoising_against_the_clean_copies"
        ],
    ),
    "the DDIM reward ratio reuses the configured sampler": (
        "recipes/diagnostics.py",
        'r_ddim = agent.phi.denoise(reward, guidance, sampler="ddim")',
        "r_ddim = agent.phi.denoise(reward, guidance)",
        [
            "tests/test_recipe.py::test_evaluation_diagnostics_measure_denoising_against_the_clean_copies"
        ],
    ),
    "a run with nothing to denoise starts silently": (
        "recipes/settings.py",
        "messages = (*nothing_to_denoise(settings), *withheld(cfg).values())",
        "messages = (*withheld(cfg).values(),)",
        ["tests/test_settings.py::test_a_run_with_nothing_to_denoise_says_so_at_start"],
    ),
    "the paper preset trains zeta with the critic": (
        "recipes/presets.py",
        '"zeta_grad": "bisim",  # Alg. 1',
        '"zeta_grad": "both",  # Alg. 1',
        ["tests/test_settings.py::test_paper_preset_is_table_ii_and_algorithm_1_field_by_field"],
    ),
    "the target networks never move": (
        "recipes/sac_cadiff.py",
        "            agent.target_updater.step()",
        "            pass",
        ["tests/test_recipe.py::test_an_update_moves_the_target_critic_by_tau_toward_the_critic"],
    ),
    "term B beside term A drops its c_k weight": (
        "cadiff_torchrl/objectives/adm.py",
        "term_b = (cb * pred[n:] - eps_b).pow(2).mean()",
        "term_b = (pred[n:] - eps_b).pow(2).mean()",
        ["tests/test_adm_loss.py::test_term_b_weighs_the_prediction_by_c_k_in_both_branches"],
    ),
    "a buffer transform's explicit next key is transformed twice": (
        "cadiff_torchrl/envs/kernels.py",
        "            if unravel_key(where) not in found:",
        "            if True:",
        ["tests/test_transforms.py -k explicit_next_keys"],
    ),
    "the bisimulation's samples ignore where term B alone trains": (
        "cadiff_torchrl/objectives/diffusion_bisimulation.py",
        "return denoiser.delta if self.end_at_delta else 0",
        "return 0",
        ["tests/test_gradient_table.py -k term_b_alone"],
    ),
    "the pairwise form asks for no target encoder": (
        "cadiff_torchrl/objectives/diffusion_bisimulation.py",
        "return isinstance(self.loss, PairwiseBisimulationLoss)",
        "return False",
        ["tests/test_gradient_table.py"],
    ),
    "CaDiffLoss lets the actor loss train the front-end": (
        "cadiff_torchrl/objectives/cadiff.py",
        "params = [p for name, ps in groups if name in row for p in ps]",
        "params = list(self.parameters())",
        ["tests/test_frontend.py -k update_shape"],
    ),
    "CaDiffLoss ignores the bisimulation weight": (
        "cadiff_torchrl/objectives/cadiff.py",
        'return {n: self.bisim_weight if n.startswith("loss_bisim") else 1.0 for n in names}',
        "return {n: 1.0 for n in names}",
        ["tests/test_frontend.py -k update_shape"],
    ),
    # resume=auto, the method group, the campaign tables
    "a continued run keeps the lost segment's rows": (
        "recipes/rundir.py",
        "        if len(kept) != len(lines):",
        "        if False:",
        ["tests/test_resume_auto.py::test_auto_continues_a_stopped_run_and_skips_a_finished_one"],
    ),
    "resume=auto continues a run of another config": (
        "recipes/rundir.py",
        "    if diffs:\n        raise CheckpointMismatch(",
        "    if False:\n        raise CheckpointMismatch(",
        [
            "tests/test_resume_auto.py::test_auto_refuses_a_folder_of_another_config_naming_the_field"
        ],
    ),
    "a finished run is built and run again": (
        "recipes/rundir.py",
        'return summary if summary.get("frames", 0) >= total_frames else None',
        "return None",
        ["tests/test_resume_auto.py::test_auto_continues_a_stopped_run_and_skips_a_finished_one"],
    ),
    "a save overwrites the buffer folder of the checkpoint in place": (
        "recipes/checkpoint.py",
        "folder = Path(tempfile.mkdtemp(prefix=prefix, dir=path.parent))",
        'folder = path.parent / f"{path.name}.buffer"\n'
        "        shutil.rmtree(folder, ignore_errors=True)",
        [
            "tests/test_resume_auto.py::"
            "test_a_save_killed_before_its_commit_leaves_the_previous_checkpoint"
        ],
    ),
    "method=paper is our method": (
        "recipes/presets.py",
        '"paper": {"variant": "cadiff", **paper_method()}',
        '"paper": {"variant": "cadiff"}',
        ["tests/test_sweep.py"],
    ),
    "the reference tables compare at each run's own last frame": (
        "recipes/ranking.py",
        'curve = [v for step, v in run["curve"] if step <= frames]',
        'curve = [v for step, v in run["curve"]]',
        ["tests/test_tables.py"],
    ),
    "CrossQ's BatchRenorm keeps TorchRL's 10,000-update warm-up": (
        "recipes/algos.py",
        "CROSSQ_RENORM_WARMUP = 100_000",
        "CROSSQ_RENORM_WARMUP = 10_000",
        ["tests/test_recipe.py::test_auto_settings_per_algo"],
    ),
    "a BatchRenorm actor acts on batch statistics": (
        "recipes/algos.py",
        "        self.actor.eval()\n",
        "        pass\n",
        ["tests/test_recipe.py::test_crossq_batch_renorm_actor_acts_on_its_running_statistics"],
    ),
    "benchmark kit ignores the method": (
        "benchmarks/kit.py",
        "method=name,",
        "method=None,",
        ["tests/test_cost_table.py::test_recipe_trainer_builds_any_method_and_names_a_wrong_one"],
    ),
    "the cost table counts no Kalman step": (
        "benchmarks/cost_table.py",
        '    whitened = getattr(denoiser, "whitened", False)  # a KalmanStep has no whitening',
        "    whitened = denoiser.whitened",
        ["tests/test_cost_table.py::test_every_denoiser_on_the_path_is_counted_as_theta"],
    ),
    "permutation p drops the observed split": (
        "recipes/ranking.py",
        "at_least += statistics.mean(first) - statistics.mean(rest) >= observed - 1e-9",
        "at_least += statistics.mean(first) - statistics.mean(rest) > observed + 1e-9",
        ["tests/test_tables.py"],
    ),
    "ranking never separates": (
        "recipes/ranking.py",
        "separated = p <= SEPARATED_P",
        "separated = p < SEPARATED_P",
        ["tests/test_tables.py"],
    ),
    "a rerun's config loses what it saved": (
        "recipes/config.py",
        "return OmegaConf.merge(structured(), saved)",
        "return OmegaConf.merge(saved, structured())",
        ["tests/test_campaign_results.py"],
    ),
    "the README section keeps the report's heading levels": (
        "recipes/tables.py",
        '"#" + line if line.startswith("#") else line',
        "line",
        ["tests/test_tables.py"],
    ),
    "the README section loses the text after it": (
        "recipes/tables.py",
        'return f"{head}{README_START}{newline * 2}{body}{newline * 2}{README_END}{tail}"',
        'return f"{head}{README_START}{newline * 2}{body}{newline * 2}{README_END}"',
        ["tests/test_tables.py"],
    ),
    "make_config takes an unknown method": (
        "recipes/sac_cadiff.py",
        "if method is not None and method not in methods():",
        "if False:",
        ["tests/test_settings.py::test_make_config_names_a_wrong_preset_or_method"],
    ),
    "the ranking's sentence swaps within and below the spread": (
        "recipes/ranking.py",
        "(below if separated else within).append",
        "(within if separated else below).append",
        ["tests/test_tables.py"],
    ),
    "the README section drops its learning curves": (
        "recipes/tables.py",
        "    if images:\n",
        "    if False:\n",
        ["tests/test_tables.py::test_readme_option_rewrites_only_its_section_with_the_report"],
    ),
    "make_config takes an unknown preset": (
        "recipes/sac_cadiff.py",
        "if preset not in PRESETS:",
        "if False:",
        ["tests/test_settings.py::test_make_config_names_a_wrong_preset_or_method"],
    ),
    "the README section turns Windows line endings into Unix ones": (
        "recipes/tables.py",
        'newline = "\\r\\n" if "\\r\\n" in readme else "\\n"',
        'newline = "\\n"',
        ["tests/test_tables.py::test_readme_option_rewrites_only_its_section_with_the_report"],
    ),
    "--readme draws the curves before checking the README": (
        "recipes/tables.py",
        'write_readme_section(args.readme, "", dry_run=True)',
        "pass",
        [
            "tests/test_tables.py::test_readme_option_refuses_a_file_without_its_markers_before_drawing"
        ],
    ),
    "the README links the curves from the current folder": (
        "recipes/tables.py",
        "os.path.relpath(p.resolve(), folder)",
        "os.path.relpath(p.resolve())",
        [
            "tests/test_tables.py::test_readme_links_the_curves_plot_curves_wrote_relative_to_the_readme"
        ],
    ),
    "a started run counts as finished": (
        "recipes/runs.py",
        'if not (log_dir / name / "summary.json").is_file()',
        "if not (log_dir / name).is_dir()",
        [
            "tests/test_tables.py::test_grid_runs_names_each_run_of_the_sweep_and_the_unfinished_ones"
        ],
    ),
    "the delta table mixes the paper's method into our columns": (
        "recipes/ranking.py",
        'column = str(run["delta"]) if variant == "cadiff" else f"{run[\'delta\']} ({variant})"',
        'column = str(run["delta"])',
        ["tests/test_tables.py::test_tables_average_final_returns_over_seeds"],
    ),
    "a tier-2 experiment changes more than its env": (
        "recipes/conf/experiment/campaign_tier2_noise01.yaml",
        "  reward_noise: 0.1\n",
        "  reward_noise: 0.1\nadm:\n  delta: 3\n",
        ["tests/test_sweep.py::test_a_campaign_composes_tier_1s_schedule_for_every_method"],
    ),
    "a tier-2 experiment runs on another budget": (
        "recipes/conf/experiment/campaign_tier2_ablations.yaml",
        "      seed: 0,1,2\n",
        "      seed: 0,1,2\ncollector:\n  total_frames: 20_000\n",
        ["tests/test_sweep.py::test_a_campaign_composes_tier_1s_schedule_for_every_method"],
    ),
    "a tier-2 experiment writes into tier 1's run folders": (
        "recipes/conf/experiment/campaign_tier2_baselines.yaml",
        "      +method: dmbp,dbc\n",
        "      +method: sac,dbc\n",
        ["tests/test_sweep.py::test_the_campaign_experiments_write_disjoint_run_folders"],
    ),
    "a run's randomness depends on its budget": (
        "recipes/sac_cadiff.py",
        'seed = purpose_seed(cfg.seed, "segment", self.segment)',
        'seed = purpose_seed(cfg.seed + cfg.collector.total_frames, "segment", self.segment)',
        ["tests/test_resume_auto.py::test_auto_continues_a_stopped_run_and_skips_a_finished_one"],
    ),
    "the campaign's evaluation period does not divide its budgets": (
        "recipes/conf/experiment/campaign_tier1.yaml",
        "  every_frames: 5_000\n  episodes: 5\n",
        "  every_frames: 7_000\n  episodes: 5\n",
        ["tests/test_sweep.py::test_a_campaign_composes_tier_1s_schedule_for_every_method"],
    ),
    "a checkpoint consumes a random stream": (
        "recipes/sac_cadiff.py",
        "checkpoint.save(path or self.ckpt_path, self.state(), buffer)",
        "torch.rand(1)\n        checkpoint.save(path or self.ckpt_path, self.state(), buffer)",
        ["tests/test_reproduction.py::test_the_checkpoint_period_does_not_change_a_run"],
    ),
    "a checkpoint resets a random stream": (
        "recipes/sac_cadiff.py",
        "checkpoint.save(path or self.ckpt_path, self.state(), buffer)",
        "torch.manual_seed(self.frames)\n"
        "        checkpoint.save(path or self.ckpt_path, self.state(), buffer)",
        ["tests/test_reproduction.py::test_the_checkpoint_period_does_not_change_a_run"],
    ),
    "a checkpoint starts a segment": (
        "recipes/sac_cadiff.py",
        "every = self.cfg.collector.reseed_every_frames or total",
        "every = self.cfg.checkpoint.every_frames or total",
        ["tests/test_reproduction.py::test_the_checkpoint_period_does_not_change_a_run"],
    ),
    "an old config loses its segments": (
        "recipes/config.py",
        'saved, "collector.reseed_every_frames", saved.checkpoint.every_frames, merge=True',
        'saved, "collector.reseed_every_frames", 10_000, merge=True',
        [
            "tests/test_reproduction.py::test_a_config_from_before_the_reseed_period_keeps_its_segments"
        ],
    ),
    "a summary forgets the machine": (
        "recipes/sac_cadiff.py",
        '"machine": machine(),  # of the process that ended the run',
        "",
        ["tests/test_reproduction.py::test_a_summary_records_the_machine_and_tables_list_it"],
    ),
    "the headroom runs join the ranking": (
        "recipes/tables.py",
        "runs = [run for run in runs if not is_headroom(run)]",
        "runs = list(runs)",
        [
            "tests/test_tables.py::test_headroom_runs_get_their_own_table_and_stay_out_of_the_ranking"
        ],
    ),
    "the headroom runs share the control's label": (
        "recipes/runs.py",
        'extra.append(f"reward_noise={float(cfg.env.reward_noise):g}")',
        "pass",
        [
            "tests/test_tables.py::test_headroom_runs_get_their_own_table_and_stay_out_of_the_ranking"
        ],
    ),
    "the bisimulation's table row forgets zeta (the front-end follows the table)": (
        "cadiff_torchrl/spec.py",
        '"loss_bisim_state": frozenset({"encoder"}),',
        '"loss_bisim_state": frozenset(),',
        ["tests/test_gradient_table.py::test_each_loss_reaches_exactly_its_table_parameters"],
    ),
    "the actor loss routed by the critic's row": (
        "cadiff_torchrl/objectives/cadiff.py",
        'row = self.frontend.table["loss_actor"]',
        'row = self.frontend.table["loss_qvalue"]',
        ["tests/test_gradient_table.py -k separate"],
    ),
    "the optimiser skips a group of the table": (
        "cadiff_torchrl/objectives/cadiff.py",
        "            if unique:\n                groups.append(",
        '            if unique and name != "theta":\n                groups.append(',
        ["tests/test_gradient_table.py -k optimiser"],
    ),
    "the replay buffer stores the recurrent states it should drop": (
        "cadiff_torchrl/replay.py",
        "        self.extend(storable(data, streams=self.blocks))",
        "        self.extend(data.reshape(1, -1) if self.blocks else data.reshape(-1))",
        ["tests/test_carry.py", "tests/test_gradient_table.py -k separate_encoders_acts"],
    ),
    "the information ratio scores the noisy input as the output": (
        "cadiff_torchrl/metrics/information.py",
        "return float(unexplained_fraction(features, clean).mean() / before)",
        "return float(unexplained_fraction(noisy, clean).mean() / before)",
        ["tests/test_information.py"],
    ),
    "the information ratio's least squares on the CPU's default driver (gelsy)": (
        "cadiff_torchrl/metrics/information.py",
        'coef = torch.linalg.lstsq(f, y, driver="gelsd").solution',
        "coef = torch.linalg.lstsq(f, y).solution",
        ["tests/test_information.py"],
    ),
    "zeta's latent probe reads the noisy observation as the latent": (
        "recipes/diagnostics.py",
        'keep("zeta", s_tilde, td.get(keys.OBSERVATION), clean)',
        'keep("zeta", td.get(keys.OBSERVATION), td.get(keys.OBSERVATION), clean)',
        ["tests/test_diagnostics.py -k probed"],
    ),
    "the latent probe fits every feature set's target from the noisy observation": (
        "benchmarks/experiments/bench_latent_probe.py",
        "name: float(unexplained_fraction(x, clean).mean())",
        'name: float(unexplained_fraction(data["noisy"], clean).mean())',
        ["tests/test_latent_probe.py"],
    ),
    "the information ratio's fit has no intercept and no centring": (
        "cadiff_torchrl/metrics/information.py",
        "    f = f - f.mean(0)\n    y = y - y.mean(0)\n",
        "",
        ["tests/test_information.py"],
    ),
    "theta's latent information ratio reads the clean latent as theta's output": (
        "recipes/diagnostics.py",
        'keep("latent", s_hat, s_tilde, z_clean)',
        'keep("latent", z_clean, s_tilde, z_clean)',
        ["tests/test_diagnostics.py -k information"],
    ),
    "DMBP's information ratio reads the clean observation as theta's output": (
        "recipes/diagnostics.py",
        'keep("obs", s_hat, obs, clean)',
        'keep("obs", clean, obs, clean)',
        ["tests/test_diagnostics.py -k information"],
    ),
    "the gradient table forgets that the critic trains zeta": (
        "cadiff_torchrl/spec.py",
        '"loss_qvalue": frozenset({"qvalue", "encoder"}),',
        '"loss_qvalue": frozenset({"qvalue"}),',
        ["tests/test_gradient_table.py::test_each_loss_reaches_exactly_its_table_parameters"],
    ),
    "the spec puts theta on the path whatever it says": (
        "cadiff_torchrl/spec.py",
        "return self.theta is not None and self.theta.denoises and self.theta.on_path",
        "return self.theta is not None and self.theta.denoises",
        ["tests/test_spec.py::test_each_variant_s_rl_loss_reads_the_state_it_should"],
    ),
    "the builder ignores the actor's own encoder": (
        "cadiff_torchrl/build.py",
        "    if spec.separate_actor_encoder:\n",
        "    if False:\n",
        ["tests/test_gradient_table.py -k separate"],
    ),
    "the default spec is not the recipe's default": (
        "cadiff_torchrl/spec.py",
        "    noise_momentum: float = 0.05\n",
        "    noise_momentum: float = 0.1\n",
        ["tests/test_spec.py::test_the_default_spec_is_the_recipes_cadiff_on_the_latent"],
    ),
    "theta's loss never reaches zeta through the latent guidance": (
        "cadiff_torchrl/frontend.py",
        "if zeta_t is not None and not self.theta_trains_zeta:",
        "if zeta_t is not None:",
        [
            "tests/test_theta_latent_guidance.py::test_the_kalman_predictor_trains_zeta_only_when_the_spec_says"
        ],
    ),
    "the gradient table forgets theta_trains_zeta": (
        "cadiff_torchrl/spec.py",
        'table["loss_adm_state"] = table["loss_adm_state"] | {"encoder"}',
        'table["loss_adm_state"] = table["loss_adm_state"]',
        [
            "tests/test_theta_latent_guidance.py::test_the_kalman_predictor_trains_zeta_only_when_the_spec_says"
        ],
    ),
    "the Kalman step's loss detaches its guidance": (
        "cadiff_torchrl/modules/kalman.py",
        "loss = (self.step.network(guidance) - x.detach()).pow(2).mean()",
        "loss = (self.step.network(guidance.detach()) - x.detach()).pow(2).mean()",
        [
            "tests/test_theta_latent_guidance.py::test_the_kalman_predictor_trains_zeta_only_when_the_spec_says"
        ],
    ),
    "the update guides theta on o_(t+1) by zeta's latent of t - 1": (
        "cadiff_torchrl/frontend.py",
        "z_t = batch.get((keys.NEXT, keys.PREV_LATENT)) if latent is None else latent",
        "z_t = batch.get(keys.PREV_LATENT) if latent is None else latent",
        [
            "tests/test_theta_latent_guidance.py::test_an_update_denoises_as_acting_did_from_the_stored_latents"
        ],
    ),
    "acting carries theta's output, not zeta's latent, as the latent guidance": (
        "cadiff_torchrl/acting.py",
        "out.append(CarryForward(keys.LATENT, keys.PREV_LATENT, shape=(latent,)))",
        "out.append(CarryForward(keys.STATE_DENOISED, keys.PREV_LATENT, shape=(latent,)))",
        [
            "tests/test_theta_latent_guidance.py::test_acting_guides_theta_by_zetas_latent_of_the_step_before"
        ],
    ),
    "SURE drops its divergence term": (
        "cadiff_torchrl/metrics/sure.py",
        "return (fy - y).pow(2) - var + 2.0 * divergence, var",
        "return (fy - y).pow(2) - var, var",
        ["tests/test_sure.py"],
    ),
    "SURE's probe ignores the per-dimension noise": (
        "cadiff_torchrl/metrics/sure.py",
        "divergence = var * probe * (denoise(y + step * probe) - fy) / step",
        "divergence = var.mean() * probe * (denoise(y + step * probe) - fy) / step",
        ["tests/test_sure.py"],
    ),
    "SURE's standard error forgets the number of steps": (
        "recipes/diagnostics.py",
        'out[f"{name}_sure_se"] = spread / n**0.5 / (noise / n)',
        'out[f"{name}_sure_se"] = spread / (noise / n)',
        ["tests/test_sure.py::test_sure_s_standard_error_is_its_spread_over_independent_draws"],
    ),
    "training logs no SURE": (
        "recipes/sac_cadiff.py",
        'logged.update({f"train/{k}": v for k, v in sure.items()})',
        "pass",
        ["tests/test_sure.py::test_a_run_logs_sure_where_the_noise_model_holds"],
    ),
    "SURE reads the latent theta as if its noise were known": (
        "recipes/diagnostics.py",
        "if _theta_on_obs(agent) and min(agent.obs_noise_std) > 0:",
        "if agent.theta is not None and min(agent.obs_noise_std) > 0:",
        ["tests/test_sure.py::test_a_run_logs_sure_where_the_noise_model_holds"],
    ),
    "the env's own noise divides by the clean copies": (
        "recipes/settings.py",
        "        if cfg.env[field] > 0:\n",
        "        if cfg.env[field] > 1e9:\n",
        ["tests/test_sure.py::test_an_env_s_own_noise_withholds_the_clean_copy_ratios"],
    ),
    "the README's headroom summary drifts from the tables": (
        "README.md",
        "clean observations 485.4 ± 374.5",
        "clean observations 485.5 ± 374.5",
        [
            "tests/test_campaign_results.py::test_the_readmes_headroom_numbers_are_the_results_tables"
        ],
    ),
    "the README's headline drifts from the tables": (
        "README.md",
        "| `HopperBulletEnv-v0-P` | 21.6 ± 1.5 |",
        "| `HopperBulletEnv-v0-P` | 21.7 ± 1.5 |",
        [
            "tests/test_campaign_results.py::test_the_readmes_headline_numbers_are_the_results_tables"
        ],
    ),
    "the SURE gate opens when phi makes the reward worse": (
        "recipes/diagnostics.py",
        "        return self.ratio < 1.0\n",
        "        return self.ratio > 1.0\n",
        ["tests/test_sure.py -k gate"],
    ),
    "the SURE gate never reaches the front-end": (
        "recipes/diagnostics.py",
        "        setattr(frontend, self.switch, on)\n",
        "        pass\n",
        ["tests/test_sure.py -k gate"],
    ),
    "the 150k runs take tier 1's folders": (
        "recipes/conf/experiment/campaign_tier2_150k.yaml",
        "logger:\n  log_dir: runs/campaign_150k\n",
        "",
        ["tests/test_sweep.py::test_the_campaign_experiments_write_disjoint_run_folders"],
    ),
    "theta's window holds o_t itself": (
        "cadiff_torchrl/envs/previous_window.py",
        "obs, action = tensordict.get(self.in_keys[0]), tensordict.get(self.in_keys[1])",
        "obs, action = next_tensordict.get(self.in_keys[0]), tensordict.get(self.in_keys[1])",
        ["tests/test_theta_first.py"],
    ),
    "theta's window at t + 1 not moved on": (
        "cadiff_torchrl/frontend.py",
        "return {keys.PREV_WINDOW: next_window(window, batch.get(keys.OBSERVATION), action)}",
        "return {keys.PREV_WINDOW: window}",
        ["tests/test_theta_first.py"],
    ),
    "acting runs zeta before a theta-first theta": (
        "cadiff_torchrl/acting.py",
        "parts: tuple = (GatedTheta(frontend), *encoders, actor)",
        "parts: tuple = (*encoders, GatedTheta(frontend), actor)",
        ["tests/test_theta_first.py"],
    ),
    "theta-first zeta reads the raw observation": (
        "cadiff_torchrl/build.py",
        "obs_key=keys.STATE_DENOISED if spec.theta_first else keys.OBSERVATION,",
        "obs_key=keys.OBSERVATION,",
        ["tests/test_theta_first.py"],
    ),
    "the replay stores theta's next window": (
        "cadiff_torchrl/replay.py",
        "    drop.append((keys.NEXT, keys.PREV_WINDOW))",
        "    pass",
        ["tests/test_theta_first.py"],
    ),
    "the Kalman gain reads the noise std as its variance": (
        "cadiff_torchrl/modules/kalman.py",
        "    return prior / (prior + noise_var)",
        "    return prior / (prior + noise_var.sqrt())",  # std for variance
        ["tests/test_theta_first.py"],
    ),
    "the Kalman step calibrates on nothing": (
        "cadiff_torchrl/frontend.py",
        'return {"kalman_gain": float(self.theta.calibrate(x, guidance).mean())}',
        'return {"kalman_gain": float(self.theta.gain.mean())}',
        ["tests/test_theta_first.py"],
    ),
    "adm.state_space ignored": (
        "recipes/variants.py",
        '    if space == "latent" and state_space == "observation":',
        "    if False:",
        ["tests/test_theta_first.py"],
    ),
    "a renamed option loses its saved value": (
        "recipes/config.py",
        "            OmegaConf.update(saved, name, saved[group].pop(old), merge=True)",
        "            saved[group].pop(old)",
        ["tests/test_campaign_results.py"],
    ),
    "acting's gated theta ignores the switch": (
        "cadiff_torchrl/acting.py",
        '        if self.__dict__["frontend"].state_on_path:',
        "        if True:",
        ["tests/test_theta_first.py"],
    ),
    "theta's gate never reads the evaluation's SURE": (
        "recipes/sac_cadiff.py",
        "            quality.update(self.state_gate.step(self.agent.frontend, quality))",
        "            pass",
        ["tests/test_theta_first.py"],
    ),
    "theta's gate starts on": (
        "cadiff_torchrl/spec.py",
        "and self.theta.denoises and self.theta.on_path is True",
        "and self.theta.denoises and bool(self.theta.on_path)",
        ["tests/test_theta_first.py"],
    ),
}


#: what a mutation's copy of the repository leaves out (environments, caches, run folders)
NOT_COPIED = shutil.ignore_patterns(
    ".git", ".venv", "venv", "__pycache__", "*.egg-info", ".*_cache", "runs", "outputs", "multirun"
)


def run(name: str, path: str, old: str, new: str, tests: list[str]) -> bool:
    """Apply one mutation to a temporary copy of the repository and run its tests there;
    True when a test failed (the mutation was caught). The working tree is never touched.
    A pytest run that could not collect or run (exit code >= 2) stops the script: it would
    hide a gap."""
    source = (ROOT / path).read_text()
    if source.count(old) != 1:
        raise SystemExit(f"{name}: snippet not found exactly once in {path}")
    with tempfile.TemporaryDirectory(prefix="mutation_") as tmp:
        copy = Path(tmp) / ROOT.name
        shutil.copytree(ROOT, copy, ignore=NOT_COPIED)
        (copy / path).write_text(source.replace(old, new))
        # default tests only: each mechanism is guarded by the suite CI runs
        # a selector may carry its own pytest options ("tests/x.py -k name")
        selectors = [arg for selector in tests for arg in selector.split()]
        cmd = [sys.executable, "-m", "pytest", "-q", "-x", "-m", "not slow", *selectors]
        # the copy's packages come first (python -m puts the copy, its cwd, first on sys.path)
        result = subprocess.run(cmd, cwd=copy, capture_output=True, text=True)
    if result.returncode == 5:  # the selectors name slow tests only: no default test guards it
        return False
    if result.returncode not in (0, 1):  # 2+: collection error, usage error
        raise SystemExit(f"{name}: pytest exited {result.returncode}\n{result.stdout[-2000:]}")
    return result.returncode == 1  # a test failed


def main() -> None:
    pattern = sys.argv[1] if len(sys.argv) > 1 else ""
    survivors = []
    for name, (path, old, new, tests) in MUTATIONS.items():
        if pattern not in name:
            continue
        caught = run(name, path, old, new, tests)
        print(f"{'caught  ' if caught else 'SURVIVED'} {name}", flush=True)
        if not caught:
            survivors.append(name)
    if survivors:
        raise SystemExit(f"{len(survivors)} mutation(s) survived: {survivors}")


if __name__ == "__main__":
    main()
