"""SBEVNet model blocks; `build_model(config)` is the entry point."""
from sbevnet_jax.models.sbevnet import (
                                        INPUT_KEYS,
                                        VARIANTS,
                                        ModelSpec,
                                        SBEVNet,
                                        batch_shapes,
                                        build_model,
                                        dummy_batch,
                                        init_variables,
                                        module_init,
                                        spec_from_config,
                                        torch_default_init,
                                        validate_spec,
                                        variable_shapes,
)

__all__ = ["INPUT_KEYS", "VARIANTS", "ModelSpec", "SBEVNet", "batch_shapes", "build_model",
           "dummy_batch", "init_variables", "module_init", "torch_default_init",
           "spec_from_config", "validate_spec", "variable_shapes"]
