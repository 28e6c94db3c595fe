// The packet-level plant of aqm_plant on ns-3 (compiled at run time by cppyy; see packet.py).
//
// One bottleneck router R between a sender host S (N TCP flows) and a receiver host D:
//
//     S --access--> R --bottleneck (C frames/s, Tp/2 each way)--> D
//
// The bottleneck's queue disc is MarkQueueDisc: every arriving packet is marked (ECN-capable)
// or dropped (not ECN-capable, or p above drop_above) with the probability p that Python sets
// before each sample period, spaced as the controller's marking code says (independent marks,
// or RED's count / wait spacing: docs/controller.md).  The choices are stated in docs/plant.md
// ("The packet model").  For the validation against ns-3's own AQMs the same network can carry
// one of ns-3's queue discs instead (PlantConfig::native_disc, e.g. ns3::PieQueueDisc): then p
// and the marking code are not used, and the counters come from the disc's trace sources.
// Written for ns-3.44 from its public API; nothing here is copied from ns-3's own models.

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <deque>
#include <string>
#include <unordered_map>
#include <vector>

namespace aqm_packet
{
using namespace ns3;

// ------------------------------------------------------------------------------------------
// Counters shared by the queue disc, the TCP hooks and the plant.  Every field is cumulative
// since the start of the run; Python takes differences between samples.
struct Counters
{
    uint64_t arrivals = 0;        // packets arriving at the bottleneck queue disc
    uint64_t marks = 0;           // ECN CE marks set by the queue disc
    uint64_t early_drops = 0;     // dropped by the marking decision (not ECN-capable, or p > drop_above)
    uint64_t overflow_drops = 0;  // dropped because the buffer was full
    uint64_t tx_starts = 0;       // frames whose transmission on the bottleneck started
    uint64_t tx_full = 0;         // ... of them full frames (frame_bytes, i.e. an MSS of payload)
    uint64_t tx_bytes = 0;        // ... their bytes (PPP header included)
    int64_t busy_ns = 0;          // time the bottleneck spent transmitting [ns] (the frame on the wire: its part so far)
    double busy_bytes = 0.0;      // bytes it transmitted (the frame on the wire: its part so far)
    double sojourn_sum = 0.0;     // sum over tx_starts of (transmission start - arrival) [s]
    double head_sojourn = 0.0;    // (transmission start - arrival) of the last frame that left; 0 if none waits behind it [s]
    double q_integral = 0.0;      // integral of q(t) dt [packet s]
    uint64_t rtt_samples = 0;     // RTT samples taken by the senders (TCP's own estimator input)
    double rtt_sum = 0.0;         // their sum [s]
    uint64_t timeouts = 0;        // retransmission timeouts (each RTO firing)
    uint64_t recoveries = 0;      // entries into fast recovery
    uint64_t cwr = 0;             // window reductions on ECN echo (entries into CWR)
    uint64_t flows_started = 0;
    uint64_t flows_stopped = 0;
};

// ------------------------------------------------------------------------------------------
// The queue disc: marks with probability p set from outside.
class MarkQueueDisc : public QueueDisc
{
  public:
    static constexpr int kIndependent = 0, kBelow = 1, kCount = 2, kWait = 3, kForced = 4;

    static TypeId GetTypeId()
    {
        static TypeId tid = TypeId("aqm_packet::MarkQueueDisc").SetParent<QueueDisc>().SetGroupName("Aqm");
        return tid;
    }

    MarkQueueDisc()
        : QueueDisc(QueueDiscSizePolicy::SINGLE_INTERNAL_QUEUE)
    {
    }

    void Configure(uint32_t limit, double dropAbove, Ptr<UniformRandomVariable> u)
    {
        m_limit = limit;
        m_dropAbove = dropAbove;
        m_u = u;
        SetMaxSize(QueueSize(QueueSizeUnit::PACKETS, limit));
    }

    void SetProbability(double p) { m_p = p; }

    double GetProbability() const { return m_p; }

    // the controller's marking code (docs/controller.md): 0 independent marks with p; RED's
    // 1 below min_th, 2 count spacing, 3 wait spacing, 4 forced
    void SetMarking(int code) { m_marking = code; }

    int GetMarking() const { return m_marking; }

    int64_t GetCount() const { return m_count; }

    // packets in the device queue behind the disc (the router's queue q is both)
    void SetDevicePackets(uint32_t n) { m_devicePackets = n; }

  private:
    // (the plant counts arrivals, marks and drops from the queue disc's trace sources)
    bool DoEnqueue(Ptr<QueueDiscItem> item) override
    {
        // one uniform draw per arrival, whatever happens to the packet (a fixed stream)
        double u = m_u->GetValue();
        if (GetNPackets() >= m_limit)
        {
            DropBeforeEnqueue(item, "overflow");
            return false;
        }
        if (Signal(u))
        {
            bool marked = (m_p <= m_dropAbove) && Mark(item, "mark");
            if (!marked)
            {
                DropBeforeEnqueue(item, "early drop");
                return false;
            }
        }
        return GetInternalQueue(0)->Enqueue(item);
    }

    // RED's per-packet decision (Floyd and Jacobson's count, ns-3's wait), or an independent
    // draw with p; RED marks only when more than one packet is queued (as ns-3's RED)
    bool Signal(double u)
    {
        if (m_marking == kIndependent)
        {
            return u < m_p;
        }
        if (m_marking == kBelow || GetNPackets() + m_devicePackets <= 1)
        {
            m_count = -1;
            return false;
        }
        if (m_marking == kForced)
        {
            m_count = 0;
            return true;
        }
        m_count++;
        double cp = static_cast<double>(m_count) * m_p;
        double pa;
        if (m_marking == kWait)
        {
            pa = cp < 1.0 ? 0.0 : (cp < 2.0 ? m_p / (2.0 - cp) : 1.0);
        }
        else
        {
            pa = cp < 1.0 ? m_p / (1.0 - cp) : 1.0;
        }
        if (u < pa)
        {
            m_count = 0;
            return true;
        }
        return false;
    }

    Ptr<QueueDiscItem> DoDequeue() override { return GetInternalQueue(0)->Dequeue(); }

    Ptr<const QueueDiscItem> DoPeek() override { return GetInternalQueue(0)->Peek(); }

    bool CheckConfig() override
    {
        if (GetNInternalQueues() == 0)
        {
            AddInternalQueue(CreateObjectWithAttributes<DropTailQueue<QueueDiscItem>>(
                "MaxSize", QueueSizeValue(QueueSize(QueueSizeUnit::PACKETS, m_limit))));
        }
        return GetNInternalQueues() == 1 && GetNQueueDiscClasses() == 0 && GetNPacketFilters() == 0;
    }

    void InitializeParams() override {}

    uint32_t m_limit = 1;
    double m_p = 0.0;
    double m_dropAbove = 1.0;
    int m_marking = kIndependent;
    int64_t m_count = -1;
    uint32_t m_devicePackets = 0;
    Ptr<UniformRandomVariable> m_u;
};

// ------------------------------------------------------------------------------------------
// A point-to-point channel whose propagation delay can change while frames are on the wire
// and which still delivers them in order: a frame arrives at
// max(send + txTime + delay, arrival of the previous frame).  After a decrease of the delay
// the frames sent during the difference arrive together with the last one sent before it
// (a FIFO delay line; a real path change would reorder them instead).
class FifoDelayChannel : public PointToPointChannel
{
  public:
    static TypeId GetTypeId()
    {
        static TypeId tid =
            TypeId("aqm_packet::FifoDelayChannel").SetParent<PointToPointChannel>().SetGroupName("Aqm");
        return tid;
    }

    void SetOneWayDelay(Time d) { m_oneWay = d; }

    Time GetOneWayDelay() const { return m_oneWay; }

    bool TransmitStart(Ptr<const Packet> p, Ptr<PointToPointNetDevice> src, Time txTime) override
    {
        std::size_t i = (src == GetSource(0)) ? 0 : 1;
        Time now = Simulator::Now();
        Time arrival = now + txTime + m_oneWay;
        if (arrival < m_lastArrival[i])
        {
            arrival = m_lastArrival[i];
        }
        m_lastArrival[i] = arrival;
        Ptr<PointToPointNetDevice> dst = GetDestination(i);
        Simulator::ScheduleWithContext(dst->GetNode()->GetId(),
                                       arrival - now,
                                       &PointToPointNetDevice::Receive,
                                       dst,
                                       p->Copy());
        return true;
    }

  private:
    Time m_oneWay{0};
    Time m_lastArrival[2]{Time(0), Time(0)};
};

// ------------------------------------------------------------------------------------------
// TCP hooks: an RTT estimator that counts every sample TCP takes, and a congestion-control
// wrapper that counts RTO firings and entries into fast recovery.
class CountingRtt : public RttMeanDeviation
{
  public:
    void SetCounters(Counters* c) { m_counters = c; }

    void Measurement(Time t) override
    {
        m_counters->rtt_samples++;
        m_counters->rtt_sum += t.GetSeconds();
        RttMeanDeviation::Measurement(t);
    }

    Ptr<RttEstimator> Copy() const override { return CopyObject<CountingRtt>(this); }

  private:
    Counters* m_counters = nullptr;
};

template <class Base>
class Counting : public Base
{
  public:
    void SetCounters(Counters* c) { m_counters = c; }

    void CwndEvent(Ptr<TcpSocketState> tcb, const TcpSocketState::TcpCAEvent_t event) override
    {
        if (event == TcpSocketState::CA_EVENT_LOSS) // raised exactly once per RTO firing
        {
            m_counters->timeouts++;
        }
        Base::CwndEvent(tcb, event);
    }

    void CongestionStateSet(Ptr<TcpSocketState> tcb, const TcpSocketState::TcpCongState_t state) override
    {
        if (state == TcpSocketState::CA_RECOVERY)
        {
            m_counters->recoveries++;
        }
        Base::CongestionStateSet(tcb, state);
    }

    Ptr<TcpCongestionOps> Fork() override { return CopyObject<Counting<Base>>(this); }

  private:
    Counters* m_counters = nullptr;
};

// what TcpSocketBase keeps to itself: read through pointers to members formed in a derived class
struct SocketAccess : public TcpSocketBase
{
    static Ptr<TcpSocketState> Tcb(const Ptr<TcpSocketBase>& s) { return (*s).*(&SocketAccess::m_tcb); }

    static uint32_t InFlight(const Ptr<TcpSocketBase>& s) { return ((*s).*(&SocketAccess::BytesInFlight))(); }

    static TcpSocket::TcpStates_t State(const Ptr<TcpSocketBase>& s) { return ((*s).*(&SocketAccess::m_state)).Get(); }

    static void Reset(const Ptr<TcpSocketBase>& s) { ((*s).*(&SocketAccess::SendRST))(); }
};

// ------------------------------------------------------------------------------------------
struct WindowStats
{
    uint32_t flows = 0;     // flows averaged over (connection established)
    double cwnd = 0.0;      // mean congestion window [segments]
    double in_flight = 0.0; // mean bytes in flight [segments]
};

struct PlantConfig
{
    uint32_t flows = 1;
    double C = 250.0;               // bottleneck rate [frames/s]
    double Tp = 0.3;                // round-trip propagation delay [s]
    uint32_t buffer = 1000;         // packets waiting at the router: queue disc + device queue
    uint32_t frame_bytes = 1500;    // a full frame on the bottleneck (PPP + IPv4 + TCP + payload)
    uint32_t mss = 1446;            // TCP payload of a full frame
    uint32_t initial_cwnd = 1;      // [segments]
    uint32_t max_window = 1000;     // receive/send buffers [segments]
    bool cubic = false;             // congestion control: NewReno (false) or Cubic (true)
    bool ecn = true;
    double drop_above = 1.0;        // p above this: drop instead of mark
    double flows_window = 2.0;      // FlowsSeen(): a flow silent this long is gone [s]
    bool rto_linux = false;         // retransmission timer: ns-3's RFC 6298 one (false) or Linux's
    double access_ratio = 100.0;    // access and reverse links run this many times faster than C
    uint32_t seed = 0;              // ns-3 run number
    std::vector<double> start_times; // [s], one per initial flow
    // "" (the project's MarkQueueDisc, driven by p), or the TypeId of one of ns-3's own queue discs
    // (ns3::PieQueueDisc, ns3::RedQueueDisc) with its attributes as (name, value) texts; its MaxSize
    // is buffer - 1 packets like the MarkQueueDisc's
    std::string native_disc;
    std::vector<std::string> native_names;
    std::vector<std::string> native_values;
};

class Plant
{
  public:
    void Build(const PlantConfig& cfg)
    {
        m_cfg = cfg;
        m_counters = Counters();
        m_flowSeen.clear();
        RngSeedManager::SetSeed(1);
        RngSeedManager::SetRun(cfg.seed + 1);
        Config::SetDefault("ns3::TcpSocket::SegmentSize", UintegerValue(cfg.mss));
        Config::SetDefault("ns3::TcpSocket::InitialCwnd", UintegerValue(cfg.initial_cwnd));
        Config::SetDefault("ns3::TcpSocket::DelAckCount", UintegerValue(1));
        Config::SetDefault("ns3::TcpSocket::SndBufSize", UintegerValue(cfg.max_window * cfg.mss));
        Config::SetDefault("ns3::TcpSocket::RcvBufSize", UintegerValue(cfg.max_window * cfg.mss));
        Config::SetDefault("ns3::TcpSocketBase::UseEcn", StringValue(cfg.ecn ? "On" : "Off"));
        // RTO = max(MinRto, SRTT + max(ClockGranularity, 4 RTTVAR)): ns-3's defaults (1 s, 1 ms), or
        // Linux's timer (rto_min 200 ms, and 200 ms as the floor of its variance term)
        Config::SetDefault("ns3::TcpSocketBase::MinRto", TimeValue(cfg.rto_linux ? MilliSeconds(200) : Seconds(1)));
        Config::SetDefault("ns3::TcpSocketBase::ClockGranularity",
                           TimeValue(cfg.rto_linux ? MilliSeconds(200) : MilliSeconds(1)));

        m_nodes.Create(3); // 0 = S (senders), 1 = R (router), 2 = D (receivers)
        InternetStackHelper stack;
        stack.Install(m_nodes);
        stack.AssignStreams(m_nodes, 1000);
        m_sender = m_nodes.Get(0);
        m_router = m_nodes.Get(1);
        m_receiver = m_nodes.Get(2);

        // access link S <-> R: zero delay, fast, large plain device queues (never a loss)
        m_access = CreateObject<FifoDelayChannel>();
        m_sTx = MakeDevice(m_sender, m_access, false, 100000);
        m_rFromS = MakeDevice(m_router, m_access, false, 100000);
        // bottleneck R <-> D: the router's device has a one-packet device queue behind the
        // queue disc (flow control on); the reverse direction is fast
        m_bottleneck = CreateObject<FifoDelayChannel>();
        m_rTx = MakeDevice(m_router, m_bottleneck, true, 1);
        m_dTx = MakeDevice(m_receiver, m_bottleneck, false, 100000);

        m_limit = cfg.buffer - 1;
        if (cfg.native_disc.empty())
        {
            m_qdisc = CreateObject<MarkQueueDisc>();
            Ptr<UniformRandomVariable> u = CreateObject<UniformRandomVariable>();
            u->SetStream(1);
            m_qdisc->Configure(m_limit, cfg.drop_above, u);
            m_disc = m_qdisc;
        }
        else
        {
            ObjectFactory factory;
            factory.SetTypeId(cfg.native_disc);
            for (std::size_t i = 0; i < cfg.native_names.size(); i++)
            {
                factory.Set(cfg.native_names[i], StringValue(cfg.native_values[i]));
            }
            factory.Set("MaxSize", QueueSizeValue(QueueSize(QueueSizeUnit::PACKETS, m_limit)));
            m_disc = factory.Create<QueueDisc>();
            m_pie = DynamicCast<PieQueueDisc>(m_disc);
            if (m_pie)
            {
                m_pie->AssignStreams(1);
            }
            if (Ptr<RedQueueDisc> red = DynamicCast<RedQueueDisc>(m_disc))
            {
                red->AssignStreams(1);
            }
        }
        m_router->GetObject<TrafficControlLayer>()->SetRootQueueDiscOnDevice(m_rTx, m_disc);
        m_rTx->TraceConnectWithoutContext("PhyTxBegin", MakeCallback(&Plant::OnTxBegin, this));
        m_rTx->GetQueue()->TraceConnectWithoutContext("PacketsInQueue",
                                                      MakeCallback(&Plant::OnDeviceQueue, this));
        m_disc->TraceConnectWithoutContext("PacketsInQueue", MakeCallback(&Plant::OnDiscQueue, this));
        m_disc->TraceConnectWithoutContext("Enqueue", MakeCallback(&Plant::OnEnqueue, this));
        m_disc->TraceConnectWithoutContext("DropBeforeEnqueue", MakeCallback(&Plant::OnDrop, this));
        m_disc->TraceConnectWithoutContext("Mark", MakeCallback(&Plant::OnMark, this));

        Ipv4Address s = AddInterface(m_sender, m_sTx, "10.1.1.1");
        Ipv4Address r1 = AddInterface(m_router, m_rFromS, "10.1.1.2");
        Ipv4Address r2 = AddInterface(m_router, m_rTx, "10.1.2.1");
        m_dAddr = AddInterface(m_receiver, m_dTx, "10.1.2.2");
        (void)s;
        Ipv4StaticRoutingHelper routing;
        routing.GetStaticRouting(m_sender->GetObject<Ipv4>())->SetDefaultRoute(r1, 1);
        routing.GetStaticRouting(m_receiver->GetObject<Ipv4>())->SetDefaultRoute(r2, 1);

        SetRate(cfg.C);
        SetTp(cfg.Tp);

        // the receivers: one listening socket; each accepted connection discards what it reads
        m_listen = Socket::CreateSocket(m_receiver, TcpSocketFactory::GetTypeId());
        m_listen->Bind(InetSocketAddress(Ipv4Address::GetAny(), kPort));
        m_listen->Listen();
        m_listen->SetAcceptCallback(MakeNullCallback<bool, Ptr<Socket>, const Address&>(),
                                    MakeCallback(&Plant::OnAccept, this));
        for (double t : cfg.start_times)
        {
            std::size_t k = NewFlow();
            Simulator::Schedule(Seconds(t), &Plant::StartFlow, this, k);
        }
    }

    // -- inputs (between two RunUntil calls) ---------------------------------------------
    // (with a native queue disc p and the code are kept but not used: the disc decides itself)
    void SetProbability(double p)
    {
        m_p = p;
        if (m_qdisc)
        {
            m_qdisc->SetProbability(p);
        }
    }

    double GetProbability() const { return m_p; }

    void SetMarking(int code)
    {
        m_marking = code;
        if (m_qdisc)
        {
            m_qdisc->SetMarking(code);
        }
    }

    int GetMarking() const { return m_marking; }

    // the queue delay ns-3's PieQueueDisc computes with now (its m_qDelay) [s]; NaN without one
    double NativeQueueDelay() const { return m_pie ? m_pie->GetQueueDelay().GetSeconds() : std::nan(""); }

    void SetRate(double C)
    {
        uint64_t bps = static_cast<uint64_t>(std::llround(C * 8.0 * m_cfg.frame_bytes));
        uint64_t fast = static_cast<uint64_t>(std::llround(C * m_cfg.access_ratio * 8.0 * m_cfg.frame_bytes));
        m_rate = DataRate(bps);
        m_rTx->SetDataRate(m_rate);
        m_dTx->SetDataRate(DataRate(fast));
        m_sTx->SetDataRate(DataRate(fast));
        m_rFromS->SetDataRate(DataRate(fast));
    }

    void SetTp(double Tp)
    {
        m_bottleneck->SetOneWayDelay(NanoSeconds(std::llround(Tp * 0.5e9)));
    }

    // Start flows (now) or stop the most recently started ones (TCP reset) until n are active.
    void SetFlows(uint32_t n)
    {
        while (m_active.size() < n)
        {
            StartFlow(NewFlow());
        }
        while (m_active.size() > n)
        {
            std::size_t k = m_active.back();
            m_active.pop_back();
            if (m_started[k])
            {
                SocketAccess::Reset(m_flows[k]); // RST to the receiver; no more data or timers
                m_counters.flows_stopped++;
            }
            m_flows[k] = nullptr; // a flow not yet started never starts
        }
    }

    void RunUntil(int64_t t_ns)
    {
        Time until = NanoSeconds(t_ns);
        Time now = Simulator::Now();
        if (until > now)
        {
            Simulator::Stop(until - now);
            Simulator::Run();
        }
        Integrate(Simulator::Now());
        LinkUse(Simulator::Now());
    }

    // -- outputs -------------------------------------------------------------------------
    int64_t Now() const { return Simulator::Now().GetNanoSeconds(); }

    uint32_t QueueLength() const { return m_discPackets + m_devicePackets; }

    uint32_t DiscPackets() const { return m_qdisc->GetNPackets(); }

    uint32_t DevicePackets() const { return m_rTx->GetQueue()->GetNPackets(); }

    uint32_t ActiveFlows() const { return static_cast<uint32_t>(m_active.size()); }

    // the flows open at the router now, as a router's connection tracking counts them: a flow
    // (the queue disc item's 5-tuple hash, as a flow-aware router keys its flows) is open from its
    // first packet to its FIN or RST, or until it has been silent for flows_window seconds
    double FlowsSeen()
    {
        int64_t now = Simulator::Now().GetNanoSeconds();
        int64_t w = std::llround(m_cfg.flows_window * 1e9);
        uint32_t open = 0;
        for (auto it = m_flowSeen.begin(); it != m_flowSeen.end();)
        {
            const FlowSeen& f = it->second;
            if (f.closed >= 0 || now - f.last >= w)
            {
                // closed: kept one window for its stragglers (in flight at its RST); silent: gone
                int64_t end = f.closed >= 0 ? f.closed : f.last;
                it = now - end >= w ? m_flowSeen.erase(it) : std::next(it);
                continue;
            }
            ++open;
            ++it;
        }
        return static_cast<double>(open);
    }

    const Counters& GetCounters() const { return m_counters; }

    // mean congestion window and mean bytes in flight over the flows whose connection is
    // established [segments]
    WindowStats Windows() const
    {
        double cwnd = 0.0, flight = 0.0;
        uint32_t n = 0;
        for (std::size_t k : m_active)
        {
            if (!m_started[k] || SocketAccess::State(m_flows[k]) != TcpSocket::ESTABLISHED)
            {
                continue;
            }
            Ptr<TcpSocketState> tcb = SocketAccess::Tcb(m_flows[k]);
            cwnd += static_cast<double>(tcb->m_cWnd.Get()) / m_cfg.mss;
            flight += static_cast<double>(SocketAccess::InFlight(m_flows[k])) / m_cfg.mss;
            n++;
        }
        WindowStats w;
        w.flows = n;
        w.cwnd = n ? cwnd / n : 0.0;
        w.in_flight = n ? flight / n : 0.0;
        return w;
    }

    void Destroy()
    {
        m_qdisc = nullptr;
        m_pie = nullptr;
        m_disc = nullptr;
        m_flows.clear();
        m_active.clear();
        m_started.clear();
        m_listen = nullptr;
        m_flowSeen.clear();
        Simulator::Destroy();
    }

  private:
    static constexpr uint16_t kPort = 5000;

    Ptr<PointToPointNetDevice> MakeDevice(Ptr<Node> node, Ptr<FifoDelayChannel> ch, bool flowControl,
                                          uint32_t queuePackets)
    {
        Ptr<PointToPointNetDevice> dev = CreateObject<PointToPointNetDevice>();
        dev->SetAddress(Mac48Address::Allocate());
        node->AddDevice(dev);
        Ptr<DropTailQueue<Packet>> queue = CreateObjectWithAttributes<DropTailQueue<Packet>>(
            "MaxSize", QueueSizeValue(QueueSize(QueueSizeUnit::PACKETS, queuePackets)));
        dev->SetQueue(queue);
        if (flowControl)
        {
            Ptr<NetDeviceQueueInterface> ndqi = CreateObject<NetDeviceQueueInterface>();
            ndqi->GetTxQueue(0)->ConnectQueueTraces(queue);
            dev->AggregateObject(ndqi);
        }
        dev->Attach(ch);
        return dev;
    }

    Ipv4Address AddInterface(Ptr<Node> node, Ptr<NetDevice> dev, const char* addr)
    {
        Ptr<Ipv4> ipv4 = node->GetObject<Ipv4>();
        int32_t i = ipv4->AddInterface(dev);
        Ipv4Address a(addr);
        ipv4->AddAddress(i, Ipv4InterfaceAddress(a, Ipv4Mask("255.255.255.0")));
        ipv4->SetMetric(i, 1);
        ipv4->SetUp(i);
        return a;
    }

    std::size_t NewFlow()
    {
        Ptr<Socket> sock = Socket::CreateSocket(m_sender, TcpSocketFactory::GetTypeId());
        Ptr<TcpSocketBase> tcp = DynamicCast<TcpSocketBase>(sock);
        if (m_cfg.cubic)
        {
            Ptr<Counting<TcpCubic>> cc = CreateObject<Counting<TcpCubic>>();
            cc->SetCounters(&m_counters);
            tcp->SetCongestionControlAlgorithm(cc);
        }
        else
        {
            Ptr<Counting<TcpNewReno>> cc = CreateObject<Counting<TcpNewReno>>();
            cc->SetCounters(&m_counters);
            tcp->SetCongestionControlAlgorithm(cc);
        }
        Ptr<CountingRtt> rtt = CreateObject<CountingRtt>();
        rtt->SetCounters(&m_counters);
        tcp->SetRtt(rtt);
        tcp->TraceConnectWithoutContext("CongState", MakeCallback(&Plant::OnCongState, this));
        m_flows.push_back(tcp);
        m_started.push_back(false);
        m_active.push_back(m_flows.size() - 1);
        return m_flows.size() - 1;
    }

    void StartFlow(std::size_t k)
    {
        Ptr<TcpSocketBase> s = m_flows[k];
        if (!s) // stopped before its start time
        {
            return;
        }
        s->Bind();
        s->SetSendCallback(MakeCallback(&Plant::OnSendSpace, this));
        s->Connect(InetSocketAddress(m_dAddr, kPort));
        Fill(s);
        m_started[k] = true;
        m_counters.flows_started++;
    }

    static void Fill(Ptr<Socket> s)
    {
        uint32_t room = s->GetTxAvailable();
        if (room > 0)
        {
            s->Send(Create<Packet>(room));
        }
    }

    void OnSendSpace(Ptr<Socket> s, uint32_t) { Fill(s); }

    void OnCongState(TcpSocketState::TcpCongState_t, TcpSocketState::TcpCongState_t now)
    {
        if (now == TcpSocketState::CA_CWR)
        {
            m_counters.cwr++;
        }
    }

    // (TCP keeps an accepted socket while its connection lives; a reset one is let go)
    void OnAccept(Ptr<Socket> s, const Address&) { s->SetRecvCallback(MakeCallback(&Plant::OnRecv, this)); }

    void OnRecv(Ptr<Socket> s)
    {
        while (s->Recv())
        {
        }
    }

    void Integrate(Time now)
    {
        m_counters.q_integral += (now - m_lastChange).GetSeconds() * (m_discPackets + m_devicePackets);
        m_lastChange = now;
    }

    void OnDiscQueue(uint32_t, uint32_t n)
    {
        Integrate(Simulator::Now());
        m_discPackets = n;
    }

    void OnDeviceQueue(uint32_t, uint32_t n)
    {
        Integrate(Simulator::Now());
        m_devicePackets = n;
        if (m_qdisc)
        {
            m_qdisc->SetDevicePackets(n);
        }
    }

    // the queue disc's trace sources: every packet arriving at the router is enqueued or
    // dropped before the enqueue (a drop with the disc full is an overflow, any other an
    // early drop); a mark is counted when the disc marks
    void OnEnqueue(Ptr<const QueueDiscItem> item)
    {
        m_counters.arrivals++;
        Seen(item);
        m_arrivalTimes.push_back(Simulator::Now());
    }

    // a packet of a flow arrives at the router (queued or dropped): FlowsSeen's flow table
    void Seen(Ptr<const QueueDiscItem> item)
    {
        int64_t now = Simulator::Now().GetNanoSeconds();
        TcpHeader tcp;
        uint8_t flags = item->GetPacket()->PeekHeader(tcp) ? tcp.GetFlags() : 0;
        auto [it, fresh] = m_flowSeen.try_emplace(item->Hash(0));
        FlowSeen& f = it->second;
        if (!fresh && f.closed >= 0)
        {
            if (!(flags & TcpHeader::SYN))
            {
                return;                    // a straggler of a closed flow (in flight at its RST)
            }
            fresh = true;                  // a new connection on the same 5-tuple
        }
        if (fresh)
        {
            f.first = now;
            f.closed = -1;
        }
        f.last = now;
        if (flags & (TcpHeader::FIN | TcpHeader::RST))
        {
            f.closed = now;
        }
    }

    void OnDrop(Ptr<const QueueDiscItem> item, const char*)
    {
        m_counters.arrivals++;
        Seen(item);
        if (m_disc->GetNPackets() >= m_limit)
        {
            m_counters.overflow_drops++;
        }
        else
        {
            m_counters.early_drops++;
        }
    }

    void OnMark(Ptr<const QueueDiscItem>, const char*) { m_counters.marks++; }

    // a frame starts on the bottleneck: it has left the router's queue (queue disc and device
    // queue hold the packets between their arrival and this moment, in order)
    void OnTxBegin(Ptr<const Packet> p)
    {
        Time now = Simulator::Now();
        m_counters.tx_starts++;
        m_counters.tx_bytes += p->GetSize();
        if (p->GetSize() == m_cfg.frame_bytes)
        {
            m_counters.tx_full++;
        }
        if (!m_arrivalTimes.empty())
        {
            double sojourn = (now - m_arrivalTimes.front()).GetSeconds();
            m_arrivalTimes.pop_front();
            m_counters.sojourn_sum += sojourn;
            m_counters.head_sojourn = m_arrivalTimes.empty() ? 0.0 : sojourn;
        }
        // the frame before this one has been transmitted completely (one transmitter; the
        // device takes the same whole-nanosecond transmission time)
        m_busyDone += m_frameTime;
        m_bytesDone += m_frameBytes;
        m_frameStart = now;
        m_frameTime = m_rate.CalculateBytesTxTime(p->GetSize());
        m_frameBytes = p->GetSize();
    }

    // busy time and bytes transmitted up to now, the frame on the wire counted for its part so far
    void LinkUse(Time now)
    {
        Time part = std::min(now - m_frameStart, m_frameTime);
        m_counters.busy_ns = (m_busyDone + part).GetNanoSeconds();
        m_counters.busy_bytes = m_bytesDone + (m_frameTime.IsStrictlyPositive()
                                               ? m_frameBytes * part.GetSeconds() / m_frameTime.GetSeconds()
                                               : 0.0);
    }

    PlantConfig m_cfg;
    Counters m_counters;
    NodeContainer m_nodes;
    Ptr<Node> m_sender, m_router, m_receiver;
    Ptr<FifoDelayChannel> m_access, m_bottleneck;
    Ptr<PointToPointNetDevice> m_sTx, m_rFromS, m_rTx, m_dTx;
    Ptr<QueueDisc> m_disc;        // the bottleneck's root queue disc: m_qdisc, or a native one
    Ptr<MarkQueueDisc> m_qdisc;   // (null with a native disc)
    Ptr<PieQueueDisc> m_pie;      // the native disc when it is ns-3's PIE
    uint32_t m_limit = 1;
    double m_p = 0.0;
    int m_marking = MarkQueueDisc::kIndependent;
    std::deque<Time> m_arrivalTimes; // arrival times of the packets in the router (disc + device queue)
    DataRate m_rate;
    Time m_busyDone{0};          // transmission time of the frames before the last one that started
    double m_bytesDone = 0.0;    // ... and their bytes
    Time m_frameStart{0}, m_frameTime{0}; // the last frame that started: when, for how long
    double m_frameBytes = 0.0;
    Ptr<Socket> m_listen;
    Ipv4Address m_dAddr;
    std::vector<Ptr<TcpSocketBase>> m_flows;
    std::vector<bool> m_started;
    std::vector<std::size_t> m_active; // indices into m_flows, in start order
    struct FlowSeen
    {
        int64_t first = 0;   // its first packet [ns]
        int64_t last = 0;    // its last packet [ns]
        int64_t closed = -1; // its FIN or RST [ns] (-1: open)
    };
    std::unordered_map<uint32_t, FlowSeen> m_flowSeen; // flow hash -> FlowsSeen's record
    uint32_t m_discPackets = 0;
    uint32_t m_devicePackets = 0;
    Time m_lastChange{0};
};

} // namespace aqm_packet
