"""The learned action policy (SPEC §6): stop head + view head over the localization state."""

from activegeo.policy.policy import ActionPolicy, PolicyConfig, PolicyOutput, sft_loss

__all__ = ["ActionPolicy", "PolicyConfig", "PolicyOutput", "sft_loss"]
