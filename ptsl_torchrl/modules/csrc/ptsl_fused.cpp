// The grouped PTSL stack's forward and backward (ptsl_torchrl/modules/ptsl_fused.py) in C++.
//
// The same operations in the same order as the Python bodies, which stay the reference and the
// fallback: here they cost no interpreter time and no Python argument parsing per operation.
// The autograd plumbing (the autograd.Function, its vmap route) stays in Python; these are its
// `run` and `grad`.
#include <tuple>
#include <utility>

#include "fused.h"
#include "task_blocks.h"

namespace ptsl_native {

namespace {

// A layer's indices in the flat parameter list (ptsl_fused.LayerSlots; -1: absent).
struct Slots {
  int64_t weight, bias, down, up, task_weight, task_bias;
};

std::vector<Slots> unpack_layout(const std::vector<int64_t>& flat) {
  TORCH_CHECK(!flat.empty() && flat.size() % 6 == 0, "a layout is 6 indices per layer");
  std::vector<Slots> layout;
  for (size_t i = 0; i < flat.size(); i += 6) {
    layout.push_back({flat[i], flat[i + 1], flat[i + 2], flat[i + 3], flat[i + 4], flat[i + 5]});
  }
  return layout;
}

// The columns of `m` around [at, at + width) (one or two views), and those columns.
std::pair<std::vector<Tensor>, Tensor> split_columns(const Tensor& m, int64_t at, int64_t width) {
  std::vector<Tensor> rows;
  for (const Tensor& p : {m.slice(-1, 0, at), m.slice(-1, at + width)}) {
    if (p.size(-1)) rows.push_back(p);
  }
  return {rows, m.slice(-1, at, at + width)};
}

Tensor cat_columns(const std::vector<Tensor>& parts) {
  return parts.size() == 1 ? parts[0] : at::cat(parts, -1);
}

Tensor join_columns(const Tensor& rows, const Tensor& cols, int64_t at) {
  return at::cat({rows.slice(-1, 0, at), cols, rows.slice(-1, at)}, -1);
}

}  // namespace

std::tuple<Tensor, std::vector<Tensor>> ptsl_forward(const Tensor& x,
                                                     const std::vector<Tensor>& params,
                                                     const std::vector<int64_t>& flat_layout,
                                                     int64_t num_tasks,
                                                     std::optional<int64_t> task_at) {
  const auto layout = unpack_layout(flat_layout);
  TORCH_CHECK(x.dim() == 2 || x.dim() == 3, "x is (B, I) or (E, B, I)");
  const Shape lead(x.sizes().begin(), x.sizes().end() - 2);
  const int64_t batch = x.size(-2), in_dim = x.size(-1);
  const auto blocks = task_blocks(batch, num_tasks);
  const size_t last = layout.size() - 1;
  std::vector<Tensor> saved, fold_saved;

  auto buffer_for = [&](const Slots& slots, int64_t width) -> std::optional<Tensor> {
    if (slots.up < 0) return std::nullopt;
    return x.new_empty(cat_shape(lead, {batch, width + params[slots.up].size(-1) + 1}));
  };

  std::optional<Tensor> buf = buffer_for(layout[0], in_dim);
  Tensor h;
  if (buf) {
    h = buf->slice(-1, 0, in_dim);
    h.copy_(x);
  } else {
    h = x;
  }
  for (size_t i = 0; i < layout.size(); ++i) {
    const Slots& slots = layout[i];
    const Tensor& weight = params[slots.weight];
    const Tensor& bias = params[slots.bias];
    const int64_t n_out = weight.size(-2);
    int64_t n_in = weight.size(-1);
    const Tensor& task_weight = params[slots.task_weight];
    Tensor task_bias = params[slots.task_bias];
    const int64_t d_in = task_weight.size(-2), d_out = task_weight.size(-1);
    if (buf) {
      saved.push_back(*buf);
    } else if (i > 0) {
      saved.push_back(h);
    }
    const bool fold = i == 0 && task_at.has_value();
    std::vector<Tensor> weight_parts{weight};
    Tensor xd, shared_terms, projected, row_down;
    if (fold) {
      const Tensor& features = params.back();  // ([E,] T, d_z)
      const int64_t width = features.size(-1);
      n_in = in_dim;  // the row inputs only
      Tensor weight_z, down_z;
      std::tie(weight_parts, weight_z) = split_columns(weight, *task_at, width);
      std::vector<Tensor> down_parts;
      std::tie(down_parts, down_z) = split_columns(params[slots.down], *task_at, width);
      row_down = cat_columns(down_parts);
      shared_terms = mmul(features, mT(weight_z));  // c
      projected = mmul(features, mT(down_z));       // u
      Shape bias_shape = cat_shape(lead, {num_tasks, d_out});
      task_bias = at::baddbmm(task_bias.reshape({-1, 1, d_out}), projected.reshape({-1, 1, d_in}),
                              task_weight.reshape({-1, d_in, d_out}))
                      .view(bias_shape);  // b_j + u_j A_j
      xd = mmul(h, mT(row_down));
      saved.push_back(xd);
    } else if (slots.down >= 0) {
      xd = mmul(h, mT(params[slots.down]));
      saved.push_back(xd);
    } else {
      xd = h;
    }
    Tensor td = per_task_matmul(xd, task_weight, blocks, task_bias);
    Tensor y, row_weight;
    if (buf) {
      buf->slice(-1, n_in, -1).copy_(td);
      buf->select(-1, -1).fill_(1);
      std::vector<Tensor> fused_parts = weight_parts;
      fused_parts.push_back(params[slots.up]);
      fused_parts.push_back(bias.unsqueeze(-1));
      Tensor fused_weight = at::cat(fused_parts, -1);
      y = mmul(*buf, mT(fused_weight));
      row_weight = fused_weight.slice(-1, 0, n_in);
    } else {
      row_weight = cat_columns(weight_parts);
      y = mmul(h, mT(row_weight));
      y.add_(td);
      y.add_(bias.unsqueeze(-2));
    }
    if (fold) {
      add_per_task(y, y, shared_terms, blocks);
      fold_saved = {row_weight, row_down, projected};
    }
    if (i == last) {
      saved.insert(saved.end(), fold_saved.begin(), fold_saved.end());
      return {y, saved};
    }
    buf = buffer_for(layout[i + 1], n_out);
    if (!buf) {
      h = y.clamp_min_(0);
    } else {
      h = buf->slice(-1, 0, n_out);
      at::clamp_min_out(h, y, 0);
      saved.push_back(y);
    }
  }
  TORCH_CHECK(false, "unreachable: a PTSL stack has at least one layer");
}

std::tuple<std::optional<Tensor>, std::vector<std::optional<Tensor>>> ptsl_backward(
    const Tensor& grad_out, const Tensor& x, const std::vector<Tensor>& params,
    std::vector<Tensor> saved, const std::vector<int64_t>& flat_layout, int64_t num_tasks,
    std::optional<int64_t> task_at, bool needs_input_grad,
    const std::vector<bool>& needs_param_grad) {
  const auto layout = unpack_layout(flat_layout);
  const Shape lead(x.sizes().begin(), x.sizes().end() - 2);
  const int64_t in_dim = x.size(-1);
  const auto blocks = task_blocks(x.size(-2), num_tasks);
  std::vector<std::optional<Tensor>> grads(params.size());
  Tensor row_weight_0, row_down_0, projected, features;
  const int64_t features_index = static_cast<int64_t>(params.size()) - 1;
  if (task_at) {
    projected = saved.back();
    saved.pop_back();
    row_down_0 = saved.back();
    saved.pop_back();
    row_weight_0 = saved.back();
    saved.pop_back();
    features = params.back();
  }
  auto need1 = [&](int64_t k) { return k >= 0 && needs_param_grad[k]; };
  auto accumulate = [&](int64_t index, const Tensor& grad) {
    // Shared projections appear in several layers: their gradients add up, in place.
    if (!grads[index]) {
      grads[index] = grad;
    } else {
      grads[index]->add_(grad);
    }
  };

  struct Saved {
    std::optional<Tensor> buf;
    Tensor h;
    std::optional<Tensor> xd;
    std::optional<Tensor> pre;
  };
  std::vector<Saved> layers;
  size_t pos = 0;
  for (size_t i = 0; i < layout.size(); ++i) {
    const Slots& slots = layout[i];
    const int64_t n_in = i == 0 ? in_dim : params[layout[i - 1].weight].size(-2);
    Saved s;
    if (slots.up >= 0) {
      s.buf = saved[pos++];
      s.h = s.buf->slice(-1, 0, n_in);
    } else if (i > 0) {
      s.h = saved[pos++];
    } else {
      s.h = x;
    }
    if (slots.down >= 0) s.xd = saved[pos++];
    if (i + 1 < layout.size() && layout[i + 1].up >= 0) s.pre = saved[pos++];
    layers.push_back(std::move(s));
  }

  // An expanded gradient would make every batched matmul copy its blocks: one copy here.
  Tensor grad = grad_out.contiguous();
  for (int64_t i = static_cast<int64_t>(layout.size()) - 1; i >= 0; --i) {
    const Slots& slots = layout[i];
    const Saved& s = layers[i];
    const Tensor& h = s.h;
    const Tensor xd = s.xd ? *s.xd : h;
    const int64_t n_in = h.size(-1);
    const Tensor& task_weight = params[slots.task_weight];
    const int64_t d_in = task_weight.size(-2), d_out = task_weight.size(-1);
    Tensor grad_y = grad;
    if (i < static_cast<int64_t>(layout.size()) - 1) {
      const Tensor& mask = s.pre ? *s.pre : layers[i + 1].h;
      at::threshold_backward_out(grad, grad, mask, 0);  // in place: our own grad_h
    }
    const bool need_grad_h = i > 0 || needs_input_grad;
    const bool fold = i == 0 && task_at.has_value();
    const Tensor& weight = fold ? row_weight_0 : params[slots.weight];
    Tensor grad_c;
    if (fold && (need1(features_index) || need1(slots.weight))) {
      grad_c = per_task_sum(grad_y, blocks);
    }
    Tensor grad_weight, grad_td;
    if (s.buf) {
      if (need1(slots.weight) || need1(slots.up) || need1(slots.bias)) {
        Tensor grad_fused = mmul(mT(grad_y), *s.buf);  // W_SH, P_up and b at once
        grad_weight = grad_fused.slice(-1, 0, n_in);
        accumulate(slots.up, grad_fused.slice(-1, n_in, -1));
        accumulate(slots.bias, grad_fused.select(-1, -1));
      }
      grad_td = mmul(grad_y, params[slots.up]);
    } else {
      if (need1(slots.bias)) accumulate(slots.bias, grad_y.sum(-2));
      if (need1(slots.weight)) grad_weight = mmul(mT(grad_y), h);
      grad_td = grad_y;
    }
    if (need1(slots.weight)) {
      if (fold) grad_weight = join_columns(grad_weight, mmul(mT(grad_c), features), *task_at);
      accumulate(slots.weight, grad_weight);
    }
    std::optional<Tensor> grad_h;
    if (need_grad_h) grad_h = mmul(grad_y, weight);
    TaskGrads tg =
        per_task_matmul_backward(xd, task_weight, grad_td, blocks, need1(slots.task_weight),
                                 need1(slots.task_bias) || fold, need_grad_h || need1(slots.down));
    if (need1(slots.task_weight)) {
      if (fold) tg.weight->baddbmm_(projected.reshape({-1, d_in, 1}), tg.bias->unsqueeze(-2));
      accumulate(slots.task_weight, tg.weight->view(task_weight.sizes()));
    }
    if (need1(slots.task_bias)) {
      accumulate(slots.task_bias, tg.bias->view(params[slots.task_bias].sizes()));
    }
    Tensor grad_u;
    if (fold && (need1(slots.down) || need1(features_index))) {
      grad_u = at::bmm(tg.bias->unsqueeze(-2), mT(task_weight.reshape({-1, d_in, d_out})))
                   .view(cat_shape(lead, {num_tasks, -1}));
      if (need1(features_index)) {
        const int64_t w = features.size(-1);
        grads[features_index] =
            mmul(grad_c, params[slots.weight].slice(-1, *task_at, *task_at + w)) +
            mmul(grad_u, params[slots.down].slice(-1, *task_at, *task_at + w));
      }
    }
    if (!tg.input) break;
    if (slots.down >= 0) {
      const Tensor& down = fold ? row_down_0 : params[slots.down];
      if (need1(slots.down)) {
        Tensor grad_down = mmul(mT(*tg.input), h);
        if (fold) grad_down = join_columns(grad_down, mmul(mT(grad_u), features), *task_at);
        accumulate(slots.down, grad_down);
      }
      if (need_grad_h) {
        // The P_down gradient is added inside the GEMM (beta = 1).
        if (lead.empty()) {
          grad_h->addmm_(*tg.input, down);
        } else {
          grad_h->baddbmm_(*tg.input, down);
        }
      }
    } else if (need_grad_h) {
      grad_h->add_(*tg.input);
    }
    if (!need_grad_h) break;
    grad = *grad_h;
  }
  std::optional<Tensor> grad_x;
  if (needs_input_grad) grad_x = grad;
  return {grad_x, grads};
}

}  // namespace ptsl_native
