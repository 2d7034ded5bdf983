"""The `cofact_pi05` lerobot policy type, laid out as lerobot lays out its own: the config
(`configuration_cofact_pi05`), the policy (`modeling_cofact_pi05`) and the processors (`processor_cofact_pi05`), with
what they need below the loader: where a checkpoint is (`locate`, `hub`) and the word-level tokenizer.
lerobot finds the type through its plugin mechanism: the `lerobot_policy_cofact` distribution imports the three."""
