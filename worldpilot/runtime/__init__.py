"""The runtime: what turns a checkpoint into actions, shared by evaluation and the policy server.

    policy       `Policy`: a checkpoint loaded for inference (the online WAM, the prior plan, batching)
    broker       the chunk broker: one policy call per replan, the chunk's actions handed out in between
    prior_plan   `PriorPlan`: when a WAM prior is recomputed, reused or dropped (torch-free)
    prior_reuse  the reuse of a prior across decisions (`--prior-every`, the triggers)
"""
