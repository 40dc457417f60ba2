// The Python module of the fused stacks' compiled bodies (loaded by
// ptsl_torchrl/modules/native.py).
#include <torch/extension.h>

#include "fused.h"

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("ptsl_forward", &ptsl_native::ptsl_forward,
        "The grouped PTSL stack's forward: the output and the tensors its backward needs");
  m.def("ptsl_backward", &ptsl_native::ptsl_backward,
        "The grouped PTSL stack's backward: the input's and the parameters' gradients");
  m.def("care_forward", &ptsl_native::care_forward,
        "The grouped CARE encoder's forward: its outputs and the tensors its backward needs");
  m.def("care_backward", &ptsl_native::care_backward,
        "The grouped CARE encoder's backward: the observation's and the parameters' gradients");
}
