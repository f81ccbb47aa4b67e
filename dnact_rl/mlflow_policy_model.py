"""The pyfunc policy model as MLflow "models from code": :meth:`dnact_rl.tracking.MLflowTracker.log_policy_model`
logs this file (MLflow copies it into the model and runs it at load time) instead of a cloudpickled object.

The checkpoint loader comes from the model's ``model_config`` (see ``PolicyPythonModel.load_context``).
"""
from mlflow.models import set_model

from dnact_rl.tracking import PolicyPythonModel

set_model(PolicyPythonModel())
