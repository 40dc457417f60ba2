// Per-task operations on a task-grouped batch (ptsl_torchrl/modules/task_blocks.py) in C++.
//
// The same blocks of equal per-task counts as the Python module: one batched kernel per block,
// one block when T divides B, two when it does not. Tensors carry the rows on axis -2, after
// an optional leading ensemble axis.
#pragma once

#include <ATen/ATen.h>

#include <optional>
#include <vector>

namespace ptsl_native {

using at::Tensor;
using Shape = std::vector<int64_t>;

// One block of `num_tasks` consecutive tasks with `per_task` rows each (task_blocks.py).
struct Block {
  int64_t task0, task1, row0, row1, num_tasks, per_task;
};

inline std::vector<Block> task_blocks(int64_t batch, int64_t num_tasks) {
  const int64_t per_task = batch / num_tasks, extra = batch % num_tasks;
  TORCH_CHECK(per_task >= 1, "a grouped batch needs a row per task: ", batch, " rows, ", num_tasks,
              " tasks");
  if (extra == 0) return {{0, num_tasks, 0, batch, num_tasks, per_task}};
  const int64_t head = extra * (per_task + 1);
  return {{0, extra, 0, head, extra, per_task + 1},
          {extra, num_tasks, head, batch, num_tasks - extra, per_task}};
}

inline Tensor mmul(const Tensor& a, const Tensor& b) {
  return a.dim() == 2 ? at::mm(a, b) : at::bmm(a, b);
}

inline Tensor mT(const Tensor& t) { return t.transpose(-2, -1); }

inline Shape cat_shape(Shape a, std::initializer_list<int64_t> b) {
  a.insert(a.end(), b);
  return a;
}

inline Shape tail(const Tensor& t, int64_t from) {
  auto s = t.sizes();
  return Shape(s.begin() + from, s.end());
}

inline Shape with_front(int64_t front, const Shape& rest) {
  Shape s{front};
  s.insert(s.end(), rest.begin(), rest.end());
  return s;
}

inline std::vector<Tensor> split_rows(const Tensor& x, const std::vector<Block>& blocks) {
  const int64_t d = x.size(-1);
  std::vector<Tensor> out;
  for (const auto& b : blocks) {
    Tensor rows = blocks.size() == 1 ? x : x.slice(-2, b.row0, b.row1);
    out.push_back(rows.reshape({-1, b.per_task, d}));
  }
  return out;
}

inline std::vector<Tensor> split_tasks(const Tensor& table, const std::vector<Block>& blocks,
                                       int64_t nlead) {
  const Shape rest = with_front(-1, tail(table, nlead + 1));
  std::vector<Tensor> out;
  for (const auto& b : blocks) {
    Tensor part = blocks.size() == 1 ? table : table.slice(nlead, b.task0, b.task1);
    out.push_back(part.reshape(rest));
  }
  return out;
}

inline Tensor join_rows(const std::vector<Tensor>& parts, const std::vector<Block>& blocks,
                        const Shape& lead) {
  const int64_t n = parts[0].size(-1);
  const Shape shape = cat_shape(lead, {-1, n});
  if (blocks.size() == 1) return parts[0].view(shape);
  Tensor out = parts[0].new_empty(cat_shape(lead, {blocks.back().row1, n}));
  for (size_t k = 0; k < blocks.size(); ++k) {
    out.slice(-2, blocks[k].row0, blocks[k].row1).copy_(parts[k].view(shape));
  }
  return out;
}

inline Tensor join_tasks(const std::vector<Tensor>& parts, const std::vector<Block>& blocks,
                         const Shape& lead) {
  if (blocks.size() == 1) return parts[0];
  const Shape rest = tail(parts[0], 1);
  std::vector<Tensor> tables;
  for (size_t k = 0; k < blocks.size(); ++k) {
    Shape s = lead;
    s.push_back(blocks[k].num_tasks);
    s.insert(s.end(), rest.begin(), rest.end());
    tables.push_back(parts[k].view(s));
  }
  return at::cat(tables, static_cast<int64_t>(lead.size())).view(with_front(-1, rest));
}

inline Tensor per_task_matmul(const Tensor& x, const Tensor& weights,
                              const std::vector<Block>& blocks, const std::optional<Tensor>& bias) {
  const Shape lead(x.sizes().begin(), x.sizes().end() - 2);
  const int64_t nlead = static_cast<int64_t>(lead.size());
  const auto xs = split_rows(x, blocks);
  const auto ws = split_tasks(weights, blocks, nlead);
  std::vector<Tensor> parts;
  if (bias) {
    const auto bs = split_tasks(bias->unsqueeze(-2), blocks, nlead);
    for (size_t k = 0; k < blocks.size(); ++k) parts.push_back(at::baddbmm(bs[k], xs[k], ws[k]));
  } else {
    for (size_t k = 0; k < blocks.size(); ++k) parts.push_back(at::bmm(xs[k], ws[k]));
  }
  return join_rows(parts, blocks, lead);
}

struct TaskGrads {
  std::optional<Tensor> weight, bias, input;
};

inline TaskGrads per_task_matmul_backward(const Tensor& x, const Tensor& weights,
                                          const Tensor& grad, const std::vector<Block>& blocks,
                                          bool weight, bool bias, bool input) {
  const Shape lead(x.sizes().begin(), x.sizes().end() - 2);
  const int64_t nlead = static_cast<int64_t>(lead.size());
  const auto gs = split_rows(grad, blocks);
  TaskGrads out;
  if (weight) {
    const auto xs = split_rows(x, blocks);
    std::vector<Tensor> parts;
    for (size_t k = 0; k < blocks.size(); ++k) parts.push_back(at::bmm(mT(xs[k]), gs[k]));
    out.weight = join_tasks(parts, blocks, lead);
  }
  if (bias) {
    std::vector<Tensor> parts;
    for (const auto& g : gs) parts.push_back(g.sum(-2));
    out.bias = join_tasks(parts, blocks, lead);
  }
  if (input) {
    const auto ws = split_tasks(mT(weights), blocks, nlead);
    std::vector<Tensor> parts;
    for (size_t k = 0; k < blocks.size(); ++k) parts.push_back(at::bmm(gs[k], ws[k]));
    out.input = join_rows(parts, blocks, lead);
  }
  return out;
}

inline Tensor per_task_sum(const Tensor& x, const std::vector<Block>& blocks) {
  std::vector<Tensor> parts;
  for (const auto& b : blocks) {
    Tensor rows = blocks.size() == 1 ? x : x.slice(-2, b.row0, b.row1);
    parts.push_back(rows.unflatten(-2, {b.num_tasks, -1}).sum(-2));
  }
  return parts.size() == 1 ? parts[0] : at::cat(parts, -2);
}

// out = y + terms[task of row] (add_per_task); `out` may be `y` or a strided view.
inline void add_per_task(const Tensor& out, const Tensor& y, const Tensor& terms,
                         const std::vector<Block>& blocks) {
  for (const auto& b : blocks) {
    const bool one = blocks.size() == 1;
    Tensor dest = (one ? out : out.slice(-2, b.row0, b.row1)).unflatten(-2, {b.num_tasks, -1});
    Tensor rows = (one ? y : y.slice(-2, b.row0, b.row1)).unflatten(-2, {b.num_tasks, -1});
    Tensor t = one ? terms : terms.slice(-2, b.task0, b.task1);
    at::add_out(dest, rows, t.unsqueeze(-2));
  }
}

// out = table[task of row], in place (copy_per_task_); `out` may be a strided view.
inline void copy_per_task_(const Tensor& out, const Tensor& table,
                           const std::vector<Block>& blocks) {
  for (const auto& b : blocks) {
    Tensor rows = blocks.size() == 1 ? out : out.slice(-2, b.row0, b.row1);
    Tensor t = blocks.size() == 1 ? table : table.slice(-2, b.task0, b.task1);
    rows.unflatten(-2, {b.num_tasks, -1}).copy_(t.unsqueeze(-2));
  }
}

}  // namespace ptsl_native
