// The fused stacks' bodies: the `run` and `grad` of ptsl_fused.py's and care_fused.py's
// autograd functions, with their layouts flattened to integer lists.
#pragma once

#include <ATen/ATen.h>

#include <optional>
#include <tuple>
#include <vector>

namespace ptsl_native {

using Grads = std::tuple<std::optional<at::Tensor>, std::vector<std::optional<at::Tensor>>>;

// layout: six indices per layer (ptsl_fused.LayerSlots order), -1 for an absent tensor.
std::tuple<at::Tensor, std::vector<at::Tensor>> ptsl_forward(const at::Tensor& x,
                                                             const std::vector<at::Tensor>& params,
                                                             const std::vector<int64_t>& layout,
                                                             int64_t num_tasks,
                                                             std::optional<int64_t> task_at);

Grads ptsl_backward(const at::Tensor& grad_out, const at::Tensor& x,
                    const std::vector<at::Tensor>& params, std::vector<at::Tensor> saved,
                    const std::vector<int64_t>& layout, int64_t num_tasks,
                    std::optional<int64_t> task_at, bool needs_input_grad,
                    const std::vector<bool>& needs_param_grad);

// layout: embeddings, input_relu, expert_in (weight, bias), expert_out (weight, bias),
// num_tasks, detach_task_encoding, detach_task_encoding_in_attention, detach_state_encoding;
// chains: (weight, bias, relu) per linear. The outputs: [e ; z], or with `split` e and z.
std::tuple<std::vector<at::Tensor>, std::vector<at::Tensor>> care_forward(
    const at::Tensor& obs, const std::vector<at::Tensor>& params,
    const std::vector<int64_t>& layout, const std::vector<int64_t>& task_chain,
    const std::vector<int64_t>& attention_chain, bool split);

// grad_a, grad_b: the gradient of [e ; z] (grad_b unused), or with `split` those of e and z.
Grads care_backward(const std::optional<at::Tensor>& grad_a,
                    const std::optional<at::Tensor>& grad_b, const at::Tensor& obs,
                    const std::vector<at::Tensor>& params, const std::vector<at::Tensor>& saved,
                    const std::vector<int64_t>& layout, const std::vector<int64_t>& task_chain,
                    const std::vector<int64_t>& attention_chain,
                    const std::vector<int64_t>& task_params,
                    const std::vector<int64_t>& attention_params, bool split, bool needs_obs_grad,
                    const std::vector<bool>& needs_param_grad);

}  // namespace ptsl_native
