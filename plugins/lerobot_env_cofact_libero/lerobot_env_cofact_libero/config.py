"""`--env.type=cofact_libero`: lerobot's own LIBERO env (`lerobot.envs.libero.LiberoEnv`, its observation
processor, its suites, task ids, step limits and initial states) on the LIBERO this project installs.

Everything lerobot's `--env.type=libero` does is kept; creating the envs first does what that LIBERO needs in the
process that steps it: `cofact_sim.libero_setup.prepare_libero` (its paths offline, headless rendering, robosuite's
controller update under MuJoCo 3.8), with the initial states where lerobot reads them (`init_states.mirror`).
"""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.envs.configs import EnvConfig, LiberoEnv


@EnvConfig.register_subclass("cofact_libero")
@dataclass
class CofactLiberoEnv(LiberoEnv):
    def create_envs(self, n_envs: int, use_async_envs: bool = False):
        from cofact_sim.libero_setup import prepare_libero
        from lerobot_env_cofact_libero.init_states import mirror

        # a forked async worker inherits the prepared process; a spawned one would not
        if use_async_envs and n_envs > 1:
            import multiprocessing

            if multiprocessing.get_start_method(allow_none=True) not in (None, "fork"):
                raise ValueError("--env.type=cofact_libero with async envs needs the 'fork' start method "
                                 "(or --eval.use_async_envs=false)")
        prepare_libero(init_states=mirror())
        return super().create_envs(n_envs=n_envs, use_async_envs=use_async_envs)
