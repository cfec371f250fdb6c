// One raw ZeroMQ client socket speaking protocol v1 frames, for the tests
// and tools that must see exactly what goes over the wire (framing,
// envelopes, malformed requests, late replies): a REQ socket, or a DEALER
// that sends with or without the empty delimiter frame. Nothing is decoded
// here; robocse::Client (robocse/client.h) is the client for everything
// else.
//
// Thread-safety: one thread at a time (a ZeroMQ socket).
#pragma once

#include <atomic>
#include <chrono>
#include <iterator>
#include <memory>
#include <optional>
#include <string>
#include <utility>
#include <vector>
#include <zmq.hpp>
#include <zmq_addon.hpp>

namespace robocse::harness {

class RawClient {
 public:
  enum class Kind { kReq, kDealer, kDealerWithDelimiter };

  // Connects to `endpoint` on `ctx` (not owned, must outlive the client).
  RawClient(zmq::context_t* ctx, std::string endpoint, Kind kind)
      : ctx_(ctx), endpoint_(std::move(endpoint)), kind_(kind) {
    Reset();
  }

  // A new socket (after a timeout a REQ socket cannot send again).
  void Reset() {
    sock_ = std::make_unique<zmq::socket_t>(*ctx_, kind_ == Kind::kReq ? zmq::socket_type::req
                                                                        : zmq::socket_type::dealer);
    sock_->set(zmq::sockopt::linger, 0);
    sock_->connect(endpoint_);
  }

  // One request frame (after the empty delimiter for kDealerWithDelimiter).
  void Send(const std::string& bytes) {
    if (kind_ == Kind::kDealerWithDelimiter) sock_->send(zmq::message_t(), zmq::send_flags::sndmore);
    sock_->send(zmq::buffer(bytes.data(), bytes.size()), zmq::send_flags::none);
  }
  // Exactly these frames, as one message.
  void SendFrames(const std::vector<std::string>& frames) {
    std::vector<zmq::message_t> msgs;
    for (const auto& f : frames) msgs.emplace_back(f.data(), f.size());
    zmq::send_multipart(*sock_, msgs);
  }

  // The frames of the next message, or nullopt after `timeout_ms` (or as
  // soon as *abort is set, when given).
  std::optional<std::vector<std::string>> RecvFrames(int timeout_ms, const std::atomic<bool>* abort = nullptr) {
    const auto deadline = std::chrono::steady_clock::now() + std::chrono::milliseconds(timeout_ms);
    while (true) {
      if (abort && abort->load()) return std::nullopt;
      const auto left =
          std::chrono::duration_cast<std::chrono::milliseconds>(deadline - std::chrono::steady_clock::now()).count();
      if (left <= 0) return std::nullopt;
      zmq::pollitem_t item{sock_->handle(), 0, ZMQ_POLLIN, 0};
      zmq::poll(&item, 1, std::chrono::milliseconds(abort ? std::min<long>(left, 20) : left));
      if (!(item.revents & ZMQ_POLLIN)) continue;
      std::vector<zmq::message_t> msgs;
      (void)zmq::recv_multipart(*sock_, std::back_inserter(msgs));
      std::vector<std::string> out;
      for (auto& m : msgs) out.push_back(m.to_string());
      return out;
    }
  }

  Kind kind() const { return kind_; }
  const std::string& endpoint() const { return endpoint_; }

 private:
  zmq::context_t* ctx_;
  std::string endpoint_;
  Kind kind_;
  std::unique_ptr<zmq::socket_t> sock_;
};

}  // namespace robocse::harness
