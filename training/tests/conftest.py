import pytest
import torch

from dualdrive_training.synthetic import make_tiny_dataset

torch.set_num_threads(2)


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    return make_tiny_dataset(tmp_path_factory.mktemp("tiny"), drives_per_condition=3,
                             frames_per_drive=8)
