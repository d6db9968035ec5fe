//! Integration tests: libtorch is linked and computes (a forward and a backward pass on the CPU).

use tch::{Device, Kind, Tensor, nn, nn::Module, nn::OptimizerConfig};

#[test]
fn forward_and_backward_on_cpu() {
    let _rng = crate::util::torch_seeded(1);
    tch::manual_seed(0);
    let vs = nn::VarStore::new(Device::Cpu);
    let net = nn::seq()
        .add(nn::linear(vs.root() / "l1", 3, 16, Default::default()))
        .add_fn(|x| x.relu())
        .add(nn::linear(vs.root() / "l2", 16, 1, Default::default()));
    let x = Tensor::randn([64, 3], (Kind::Float, Device::Cpu));
    let y = x.sum_dim_intlist(1, true, Kind::Float);
    let mut opt = nn::Adam::default().build(&vs, 1e-2).unwrap();
    let first = net.forward(&x).mse_loss(&y, tch::Reduction::Mean).double_value(&[]);
    for _ in 0..200 {
        let loss = net.forward(&x).mse_loss(&y, tch::Reduction::Mean);
        opt.backward_step(&loss);
    }
    let last = net.forward(&x).mse_loss(&y, tch::Reduction::Mean).double_value(&[]);
    assert!(last.is_finite() && last < first / 10.0, "loss {first} -> {last}");
    // Gradients flow to every parameter.
    let loss = net.forward(&x).mse_loss(&y, tch::Reduction::Mean);
    opt.zero_grad();
    loss.backward();
    for (name, v) in vs.variables() {
        assert!(v.grad().defined(), "{name} has no gradient");
    }
}
