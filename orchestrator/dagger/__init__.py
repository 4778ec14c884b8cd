"""DAgger post-training with reflection (paper section 4.1, Algorithm 1; Table 1).

``config``: the options of a run and of an evaluation (one table each, ``options``);
``state``: a run's ``state.json``; ``loop``: the phases (``reflectvlm dagger``);
``jobs``, ``worker``, ``rollouts``: the rollout queue, its workers and one rollout;
``evaluation``: scoring checkpoints (``dagger-eval``); ``report``: summaries and
Table 1 (``dagger-table``); ``export``: ``dagger-export``; ``restore``: ``dagger-restore``
(a run made again from its export, to go on with more iterations); ``service``: the API's
runner and request bodies. Nothing is imported here: the API imports ``service`` at
startup, the workers only ``worker``.
"""
