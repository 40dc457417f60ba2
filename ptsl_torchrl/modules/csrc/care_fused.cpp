// CARE's encoder on a task-grouped batch (ptsl_torchrl/modules/care_fused.py) in C++.
//
// The same operations in the same order as the Python bodies, which stay the reference and the
// fallback; see there for the formulas.
#include <tuple>

#include "fused.h"
#include "task_blocks.h"

namespace ptsl_native {

namespace {

struct Layout {
  int64_t embeddings;
  bool input_relu;
  int64_t in_weight, in_bias, out_weight, out_bias, num_tasks;
  bool detach_task_encoding, detach_task_encoding_in_attention, detach_state_encoding;
};

Layout unpack_layout(const std::vector<int64_t>& v) {
  TORCH_CHECK(v.size() == 10, "a CARE layout is 10 integers");
  return {v[0], v[1] != 0, v[2], v[3], v[4], v[5], v[6], v[7] != 0, v[8] != 0, v[9] != 0};
}

// x W^T + b with the bias inside the GEMM.
Tensor linear(const Tensor& x, const Tensor& weight, const Tensor& bias) {
  if (x.dim() == 2) return at::addmm(bias, x, mT(weight));
  return at::baddbmm(bias.unsqueeze(-2), x, mT(weight));
}

// A small MLP on the table rows; `inputs` receives each linear's input.
Tensor chain_forward(Tensor x, const std::vector<int64_t>& chain, const std::vector<Tensor>& params,
                     std::vector<Tensor>& inputs) {
  for (size_t i = 0; i < chain.size(); i += 3) {
    inputs.push_back(x);
    x = linear(x, params[chain[i]], params[chain[i + 1]]);
    if (chain[i + 2]) x = x.relu_();
  }
  return x;
}

std::optional<Tensor> chain_backward(Tensor grad, const std::vector<int64_t>& chain,
                                     const std::vector<Tensor>& params,
                                     const std::vector<Tensor>& inputs, const Tensor& output,
                                     std::vector<std::optional<Tensor>>& grads,
                                     bool need_input_grad) {
  const int64_t n = static_cast<int64_t>(chain.size() / 3);
  for (int64_t i = n - 1; i >= 0; --i) {
    const int64_t w = chain[3 * i], b = chain[3 * i + 1];
    if (chain[3 * i + 2]) {
      // Masked by this layer's ReLU output: the next layer's input, or the chain's output.
      const Tensor& after = i + 1 < n ? inputs[i + 1] : output;
      grad = at::threshold_backward(grad, after, 0);
    }
    grads[w] = mmul(mT(grad), inputs[i]);
    grads[b] = grad.sum(-2);
    if (i > 0 || need_input_grad) grad = mmul(grad, params[w]);
  }
  if (!need_input_grad) return std::nullopt;
  return grad;
}

// w (*lead, T, K) as (*lead, T, 1, K, 1): each task's attention over the experts' columns.
Tensor expert_scale(const Tensor& w) { return w.unsqueeze(-2).unsqueeze(-1); }

}  // namespace

std::tuple<std::vector<Tensor>, std::vector<Tensor>> care_forward(
    const Tensor& obs, const std::vector<Tensor>& params, const std::vector<int64_t>& flat_layout,
    const std::vector<int64_t>& task_chain, const std::vector<int64_t>& attention_chain,
    bool split) {
  const Layout layout = unpack_layout(flat_layout);
  TORCH_CHECK(obs.dim() == 2 || obs.dim() == 3, "obs is (B, obs) or (E, B, obs)");
  std::vector<Tensor> saved;  // task inputs, attention inputs, z, w, logits, hw, obs_aug, w_aug
  const Tensor& emb = params[layout.embeddings];
  const Tensor x = layout.input_relu ? emb.relu() : emb;
  const Tensor z = chain_forward(x, task_chain, params, saved);
  const Tensor logits = chain_forward(z, attention_chain, params, saved);
  const Tensor w = at::softmax(logits, -1);
  saved.insert(saved.end(), {z, w, logits});
  const Tensor& w_in = params[layout.in_weight];
  const Tensor& b_in = params[layout.in_bias];
  const Tensor& w_out = params[layout.out_weight];
  const Tensor& b_out = params[layout.out_bias];
  const Shape lead(obs.sizes().begin(), obs.sizes().end() - 2);
  const int64_t batch = obs.size(-2), obs_dim = obs.size(-1);
  const auto blocks = task_blocks(batch, layout.num_tasks);
  const int64_t f = w_out.size(-1), d = z.size(-1);
  // The first expert layer with its bias as an extra input row, scaled per task.
  const Tensor w_aug = at::cat({w_in.movedim(-3, -2), b_in.unsqueeze(-3)}, -3);
  const Tensor w_in_t = (w_aug.unsqueeze(-4) * expert_scale(w)).flatten(-2);
  const Tensor obs_aug = obs.new_empty(cat_shape(lead, {batch, obs_dim + 1}));
  obs_aug.slice(-1, 0, obs_dim).copy_(obs);
  obs_aug.select(-1, obs_dim).fill_(1);
  const Tensor hw = per_task_matmul(obs_aug, w_in_t, blocks, std::nullopt).relu_();
  Tensor e = mmul(hw, w_out.flatten(-3, -2));
  const Tensor e_bias = mmul(w, b_out);  // the mixed output bias, per task
  saved.insert(saved.end(), {hw, obs_aug, w_aug});
  if (split) {
    add_per_task(e, e, e_bias, blocks);
    return {{e, z}, saved};
  }
  const Tensor out = obs.new_empty(cat_shape(lead, {batch, f + d}));
  add_per_task(out.slice(-1, 0, f), e, e_bias, blocks);
  copy_per_task_(out.slice(-1, f), z, blocks);
  return {{out}, saved};
}

Grads care_backward(const std::optional<Tensor>& grad_a, const std::optional<Tensor>& grad_b,
                    const Tensor& obs, const std::vector<Tensor>& params,
                    const std::vector<Tensor>& saved, const std::vector<int64_t>& flat_layout,
                    const std::vector<int64_t>& task_chain,
                    const std::vector<int64_t>& attention_chain,
                    const std::vector<int64_t>& task_params,
                    const std::vector<int64_t>& attention_params, bool split, bool needs_obs_grad,
                    const std::vector<bool>& needs_param_grad) {
  const Layout layout = unpack_layout(flat_layout);
  std::vector<std::optional<Tensor>> grads(params.size());
  const size_t n_task = task_chain.size() / 3, n_att = attention_chain.size() / 3;
  TORCH_CHECK(saved.size() == n_task + n_att + 6, "unexpected saved tensors");
  const std::vector<Tensor> task_inputs(saved.begin(), saved.begin() + n_task);
  const std::vector<Tensor> att_inputs(saved.begin() + n_task, saved.begin() + n_task + n_att);
  const size_t at = n_task + n_att;
  const Tensor &z = saved[at], &w = saved[at + 1], &logits = saved[at + 2];
  const Tensor &hw = saved[at + 3], &obs_aug = saved[at + 4], &w_aug = saved[at + 5];
  const Tensor& w_out = params[layout.out_weight];
  const Tensor& b_out = params[layout.out_bias];
  const Shape lead(obs.sizes().begin(), obs.sizes().end() - 2);
  const int64_t obs_dim = obs.size(-1);
  const auto blocks = task_blocks(obs.size(-2), layout.num_tasks);
  const int64_t k = w_out.size(-3), h = w_out.size(-2), f = w_out.size(-1);
  auto need = [&](const std::vector<int64_t>& indices) {
    for (int64_t i : indices) {
      if (needs_param_grad[i]) return true;
    }
    return false;
  };
  const bool z_trains = !layout.detach_task_encoding && need(task_params);
  std::optional<Tensor> grad_e_rows, grad_z;
  if (split) {
    grad_e_rows = grad_a;
    if (z_trains) grad_z = grad_b;
  } else {
    // The gradient may be a column slice (the critic's [x ; a] input): strided views.
    if (z_trains) grad_z = per_task_sum(grad_a->slice(-1, f), blocks);
    grad_e_rows = grad_a->slice(-1, 0, f);
  }
  std::optional<Tensor> grad_obs;
  if (!layout.detach_state_encoding && grad_e_rows) {
    const Tensor& g = *grad_e_rows;
    if (need({layout.out_weight, layout.out_bias})) {
      grads[layout.out_weight] = mmul(mT(hw), g).view(w_out.sizes());
    }
    const Tensor grad_e_bias = per_task_sum(g, blocks);
    Tensor grad_w = mmul(grad_e_bias, mT(b_out));
    if (need({layout.out_bias})) grads[layout.out_bias] = mmul(mT(w), grad_e_bias);
    const bool att_trains =
        need(attention_params) || (!layout.detach_task_encoding_in_attention && z_trains);
    if (need({layout.in_weight, layout.in_bias}) || att_trains || needs_obs_grad) {
      Tensor grad_pre = mmul(g, mT(w_out.flatten(-3, -2)));
      at::threshold_backward_out(grad_pre, grad_pre, hw, 0);
      const Tensor grad_w_in_t =
          per_task_matmul_backward(obs_aug, Tensor(), grad_pre, blocks, true, false, false)
              .weight->view(cat_shape(lead, {layout.num_tasks, obs_dim + 1, k, h}));
      const Tensor scale = expert_scale(w);
      if (needs_obs_grad) {
        const Tensor w_in_t = (w_aug.slice(-3, 0, obs_dim).unsqueeze(-4) * scale).flatten(-2);
        grad_obs = per_task_matmul(grad_pre, mT(w_in_t), blocks, std::nullopt).view(obs.sizes());
      }
      if (need({layout.in_weight, layout.in_bias})) {
        const Tensor grad_w_aug = (grad_w_in_t * scale).sum(-4);
        grads[layout.in_weight] = grad_w_aug.slice(-3, 0, obs_dim).movedim(-2, -3);
        grads[layout.in_bias] = grad_w_aug.select(-3, obs_dim);
      }
      if (att_trains) {
        grad_w = grad_w + (grad_w_in_t * w_aug.unsqueeze(-4)).sum({-3, -1});
        // softmax backward
        const Tensor grad_logits = w * (grad_w - (grad_w * w).sum(-1, true));
        auto grad_za = chain_backward(grad_logits, attention_chain, params, att_inputs, logits,
                                      grads, z_trains && !layout.detach_task_encoding_in_attention);
        if (grad_za) grad_z = grad_z ? *grad_z + *grad_za : *grad_za;
      }
    }
  }
  if (z_trains && grad_z) {
    chain_backward(*grad_z, task_chain, params, task_inputs, z, grads, false);
  }
  for (size_t i = 0; i < grads.size(); ++i) {
    if (!needs_param_grad[i]) grads[i] = std::nullopt;
  }
  return {grad_obs, grads};
}

}  // namespace ptsl_native
