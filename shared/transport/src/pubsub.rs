//! Publishers and subscribers of header + payload samples, each paired with an event service.

use core::time::Duration;

use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher as IcePublisher;
use iceoryx2::port::subscriber::Subscriber as IceSubscriber;
use iceoryx2::port::update_connections::UpdateConnections as _;
use iceoryx2::prelude::{
    Alignment, AllocationStrategy, AttributeVerifier, BackpressureStrategy, PortFactory as _,
    ServiceName, ipc,
};
use iceoryx2::sample::Sample;
use iceoryx2::sample_mut::SampleMut;
use iceoryx2::service::attribute::{AttributeKey, AttributeSet, AttributeValue};
use iceoryx2::service::builder::event::EventOpenOrCreateError;
use iceoryx2::service::builder::publish_subscribe::{
    PublishSubscribeOpenError, PublishSubscribeOpenOrCreateError,
};
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;
use occ_clock::Stopwatch;
use occ_msg::DType;

use crate::error::TransportError;
use crate::header::{Envelope, Line, PAYLOAD_ALIGN, WireHeader};
use crate::node::Transport;
use crate::spec::{Overflow, ServiceSpec};

type PubSub<H> = PubSubFactory<ipc::Service, [Line], Envelope<H>>;

/// A publisher of `H` + payload samples. Sending also notifies the paired event service, so
/// subscribers blocked in [`Subscriber::receive_timeout`] wake.
#[derive(Debug)]
pub struct Publisher<H: WireHeader> {
    service: String,
    dtype: DType,
    max_payload_bytes: usize,
    publisher: IcePublisher<ipc::Service, [Line], Envelope<H>>,
    notifier: Notifier<ipc::Service>,
}

/// A loaned sample: write the header and the payload where they lie in shared memory, then
/// [`Loan::send`]. Dropping it without sending returns the memory.
#[derive(Debug)]
pub struct Loan<'a, H: WireHeader> {
    publisher: &'a Publisher<H>,
    sample: SampleMut<ipc::Service, [Line], Envelope<H>>,
    payload_bytes: usize,
}

/// A subscriber of `H` + payload samples that blocks on the paired event service.
#[derive(Debug)]
pub struct Subscriber<H: WireHeader> {
    service: String,
    dtype: DType,
    subscriber: IceSubscriber<ipc::Service, [Line], Envelope<H>>,
    listener: Listener<ipc::Service>,
}

/// A received sample, read where it lies in shared memory. The memory returns to the publisher
/// when this is dropped (each subscriber may hold [`crate::QosSpec::borrows`] at once).
#[derive(Debug)]
pub struct Received<H: WireHeader> {
    service: String,
    dtype: DType,
    sample: Sample<ipc::Service, [Line], Envelope<H>>,
    payload_bytes: usize,
}

fn ice_err(service: &str, op: &'static str, e: impl core::fmt::Debug) -> TransportError {
    TransportError::Iceoryx {
        service: service.to_string(),
        op,
        cause: format!("{e:?}"),
    }
}

fn key(service: &str, k: &str) -> Result<AttributeKey, TransportError> {
    AttributeKey::try_from(k).map_err(|e| TransportError::InvalidName {
        what: format!("attribute key of service {service}"),
        name: k.to_string(),
        reason: format!("{e:?}"),
    })
}

fn value(service: &str, k: &str, v: &str) -> Result<AttributeValue, TransportError> {
    AttributeValue::try_from(v).map_err(|e| TransportError::InvalidName {
        what: format!("attribute value of {k} of service {service}"),
        name: v.to_string(),
        reason: format!("{e:?}"),
    })
}

fn verifier<H: WireHeader>(spec: &ServiceSpec) -> Result<AttributeVerifier, TransportError> {
    let mut verifier = AttributeVerifier::new();
    for (k, v) in spec.attributes::<H>() {
        verifier = verifier
            .require(&key(&spec.name, k)?, &value(&spec.name, k, &v)?)
            .map_err(|e| ice_err(&spec.name, "define attributes", e))?;
    }
    Ok(verifier)
}

fn service_name(spec: &ServiceSpec) -> Result<ServiceName, TransportError> {
    ServiceName::new(&spec.name).map_err(|e| TransportError::InvalidName {
        what: "service".to_string(),
        name: spec.name.clone(),
        reason: format!("{e:?}"),
    })
}

fn payload_alignment(service: &str) -> Result<Alignment, TransportError> {
    Alignment::new(PAYLOAD_ALIGN).ok_or_else(|| TransportError::InvalidQos {
        service: service.to_string(),
        reason: format!("payload alignment {PAYLOAD_ALIGN} is not a power of two"),
    })
}

/// The first attribute of ours whose value differs in `found`.
fn first_mismatch<H: WireHeader>(
    spec: &ServiceSpec,
    found: &AttributeSet,
) -> Option<TransportError> {
    for (k, expected) in spec.attributes::<H>() {
        let Ok(ak) = AttributeKey::try_from(k) else {
            continue;
        };
        let found_value = found
            .key_value(&ak, 0)
            .map(|v| v.to_string())
            .unwrap_or_else(|| "<missing>".to_string());
        if found_value != expected {
            return Some(TransportError::AttributeMismatch {
                service: spec.name.clone(),
                key: k.to_string(),
                expected,
                found: found_value,
            });
        }
    }
    None
}

fn requested_qos(spec: &ServiceSpec) -> String {
    let q = &spec.qos;
    format!(
        "publishers={} subscribers={} buffer={} history={} borrows={} overflow={:?}",
        q.publishers, q.subscribers, q.buffer, q.history, q.borrows, q.overflow
    )
}

fn builder<H: WireHeader>(
    transport: &Transport,
    spec: &ServiceSpec,
) -> Result<
    iceoryx2::service::builder::publish_subscribe::Builder<[Line], Envelope<H>, ipc::Service>,
    TransportError,
> {
    let name = service_name(spec)?;
    Ok(transport
        .node
        .service_builder(&name)
        .publish_subscribe::<[Line]>()
        .user_header::<Envelope<H>>()
        .payload_alignment(payload_alignment(&spec.name)?))
}

/// Opens the service, or creates it with the spec's attributes and QoS; maps mismatches into
/// errors that name the expected and the found values.
fn open_or_create<H: WireHeader>(
    transport: &Transport,
    spec: &ServiceSpec,
) -> Result<PubSub<H>, TransportError> {
    let q = &spec.qos;
    if q.overflow != Overflow::DropOldest && q.history > q.buffer {
        return Err(TransportError::InvalidQos {
            service: spec.name.clone(),
            reason: format!(
                "history {} exceeds buffer {} in a service that does not overwrite",
                q.history, q.buffer
            ),
        });
    }
    let verifier = verifier::<H>(spec)?;
    let result = builder::<H>(transport, spec)?
        .max_publishers(q.publishers.max(1))
        .max_subscribers(q.subscribers.max(1))
        // every publisher and subscriber may live in its own node, plus one for tools
        .max_nodes(q.publishers.max(1) + q.subscribers.max(1) + 1)
        .subscriber_max_buffer_size(q.buffer.max(1))
        .history_size(q.history)
        .subscriber_max_borrowed_samples(q.borrows.max(1))
        .enable_safe_overflow(q.overflow == Overflow::DropOldest)
        .open_or_create_with_attributes(&verifier);
    match result {
        Ok(factory) => Ok(factory),
        Err(PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(e)) => {
            Err(diagnose_open_error::<H>(transport, spec, e))
        }
        Err(e) => Err(ice_err(
            &spec.name,
            "open or create publish-subscribe service",
            e,
        )),
    }
}

/// Turns iceoryx2's terse open error into one that says what differs, by opening the service
/// again without requirements and reading what it has.
fn diagnose_open_error<H: WireHeader>(
    transport: &Transport,
    spec: &ServiceSpec,
    e: PublishSubscribeOpenError,
) -> TransportError {
    let existing = builder::<H>(transport, spec)
        .ok()
        .and_then(|b| b.open().ok());
    match e {
        PublishSubscribeOpenError::IncompatibleAttributes => {
            if let Some(factory) = &existing
                && let Some(err) = first_mismatch::<H>(spec, factory.attributes())
            {
                return err;
            }
            TransportError::AttributeMismatch {
                service: spec.name.clone(),
                key: "<unknown>".to_string(),
                expected: format!("{:?}", spec.attributes::<H>()),
                found: "<unreadable>".to_string(),
            }
        }
        PublishSubscribeOpenError::IncompatibleTypes => TransportError::IncompatibleTypes {
            service: spec.name.clone(),
            expected_header: H::WIRE_TYPE_NAME,
            align: PAYLOAD_ALIGN,
        },
        PublishSubscribeOpenError::DoesNotSupportRequestedAmountOfPublishers
        | PublishSubscribeOpenError::DoesNotSupportRequestedAmountOfSubscribers
        | PublishSubscribeOpenError::DoesNotSupportRequestedMinBufferSize
        | PublishSubscribeOpenError::DoesNotSupportRequestedMinHistorySize
        | PublishSubscribeOpenError::DoesNotSupportRequestedMinSubscriberBorrowedSamples
        | PublishSubscribeOpenError::DoesNotSupportRequestedAmountOfNodes
        | PublishSubscribeOpenError::IncompatibleOverflowBehavior => {
            let detail = match &existing {
                Some(f) => {
                    let c = f.static_config();
                    format!(
                        "{e:?}: publishers={} subscribers={} buffer={} history={} borrows={} safe_overflow={}",
                        c.max_publishers(),
                        c.max_subscribers(),
                        c.subscriber_max_buffer_size(),
                        c.history_size(),
                        c.subscriber_max_borrowed_samples(),
                        c.has_safe_overflow()
                    )
                }
                None => format!("{e:?}"),
            };
            TransportError::QosMismatch {
                service: spec.name.clone(),
                detail,
                requested: requested_qos(spec),
            }
        }
        other => ice_err(&spec.name, "open publish-subscribe service", other),
    }
}

fn event_service<H: WireHeader>(
    transport: &Transport,
    spec: &ServiceSpec,
    verifier: &AttributeVerifier,
) -> Result<iceoryx2::service::port_factory::event::PortFactory<ipc::Service>, TransportError> {
    let q = &spec.qos;
    let name = service_name(spec)?;
    transport
        .node
        .service_builder(&name)
        .event()
        .max_notifiers(q.publishers.max(1))
        .max_listeners(q.subscribers.max(1))
        .max_nodes(q.publishers.max(1) + q.subscribers.max(1) + 1)
        .open_or_create_with_attributes(verifier)
        .map_err(|e| match e {
            EventOpenOrCreateError::EventOpenError(
                iceoryx2::service::builder::event::EventOpenError::IncompatibleAttributes,
            ) => TransportError::AttributeMismatch {
                service: format!("{} (event)", spec.name),
                key: "<unknown>".to_string(),
                expected: format!("{:?}", spec.attributes::<H>()),
                found: "<unreadable>".to_string(),
            },
            other => ice_err(&spec.name, "open or create event service", other),
        })
}

impl Transport {
    /// A publisher on the service `spec` describes (opening it, or creating it with the spec's
    /// attributes and QoS if it does not exist yet).
    pub fn publisher<H: WireHeader>(
        &self,
        spec: &ServiceSpec,
    ) -> Result<Publisher<H>, TransportError> {
        let factory = open_or_create::<H>(self, spec)?;
        let q = &spec.qos;
        let backpressure = match q.overflow {
            Overflow::Block => BackpressureStrategy::RetryUntilDelivered,
            Overflow::DropOldest | Overflow::DropNewest => BackpressureStrategy::DiscardData,
        };
        let publisher = factory
            .publisher_builder()
            .initial_max_slice_len(spec.max_lines())
            .allocation_strategy(AllocationStrategy::Static)
            .max_loaned_samples(q.loans.max(1))
            .backpressure_strategy(backpressure)
            .create()
            .map_err(|e| ice_err(&spec.name, "create publisher", e))?;
        let events = event_service::<H>(self, spec, &verifier::<H>(spec)?)?;
        let notifier = events
            .notifier_builder()
            .create()
            .map_err(|e| ice_err(&spec.name, "create notifier", e))?;
        Ok(Publisher {
            service: spec.name.clone(),
            dtype: spec.dtype,
            max_payload_bytes: spec.max_payload_bytes,
            publisher,
            notifier,
        })
    }

    /// A subscriber on the service `spec` describes (opening it, or creating it with the spec's
    /// attributes and QoS if it does not exist yet).
    pub fn subscriber<H: WireHeader>(
        &self,
        spec: &ServiceSpec,
    ) -> Result<Subscriber<H>, TransportError> {
        let factory = open_or_create::<H>(self, spec)?;
        let q = &spec.qos;
        let subscriber = factory
            .subscriber_builder()
            .buffer_size(q.buffer.max(1))
            .history_request(q.history)
            .create()
            .map_err(|e| ice_err(&spec.name, "create subscriber", e))?;
        let events = event_service::<H>(self, spec, &verifier::<H>(spec)?)?;
        let listener = events
            .listener_builder()
            .create()
            .map_err(|e| ice_err(&spec.name, "create listener", e))?;
        Ok(Subscriber {
            service: spec.name.clone(),
            dtype: spec.dtype,
            subscriber,
            listener,
        })
    }
}

fn check_aligned(service: &str, addr: usize) -> Result<(), TransportError> {
    if addr.is_multiple_of(PAYLOAD_ALIGN) {
        Ok(())
    } else {
        Err(TransportError::Misaligned {
            service: service.to_string(),
            addr,
            required: PAYLOAD_ALIGN,
        })
    }
}

fn effective_dtype(service_dtype: DType, header_tag: Option<u32>) -> Result<DType, String> {
    match header_tag {
        None => Ok(service_dtype),
        Some(tag) => DType::from_raw(tag).ok_or_else(|| format!("unknown tag {tag}")),
    }
}

fn as_f32<'a>(
    service: &str,
    dtype: Result<DType, String>,
    bytes: &'a [u8],
) -> Result<&'a [f32], TransportError> {
    let mismatch = |found: String| TransportError::DTypeMismatch {
        service: service.to_string(),
        expected: "f32",
        found,
        len: bytes.len(),
    };
    match dtype {
        Ok(DType::F32) => {}
        Ok(other) => return Err(mismatch(other.name().to_string())),
        Err(e) => return Err(mismatch(e)),
    }
    // SAFETY: every bit pattern is a valid f32, and align_to only puts correctly aligned,
    // whole elements into the middle slice; prefix and suffix are checked to be empty below.
    let (prefix, floats, suffix) = unsafe { bytes.align_to::<f32>() };
    if !prefix.is_empty() {
        return Err(TransportError::Misaligned {
            service: service.to_string(),
            addr: bytes.as_ptr() as usize,
            required: core::mem::align_of::<f32>(),
        });
    }
    if !suffix.is_empty() {
        return Err(mismatch("f32 with a partial trailing element".to_string()));
    }
    Ok(floats)
}

fn as_f32_mut<'a>(
    service: &str,
    dtype: Result<DType, String>,
    bytes: &'a mut [u8],
) -> Result<&'a mut [f32], TransportError> {
    let len = bytes.len();
    let addr = bytes.as_ptr() as usize;
    let mismatch = |found: String| TransportError::DTypeMismatch {
        service: service.to_string(),
        expected: "f32",
        found,
        len,
    };
    match dtype {
        Ok(DType::F32) => {}
        Ok(other) => return Err(mismatch(other.name().to_string())),
        Err(e) => return Err(mismatch(e)),
    }
    // SAFETY: every bit pattern is a valid f32 and every f32 is valid bytes, and align_to only
    // puts correctly aligned, whole elements into the middle slice; prefix and suffix are
    // checked to be empty below.
    let (prefix, floats, suffix) = unsafe { bytes.align_to_mut::<f32>() };
    if !prefix.is_empty() {
        return Err(TransportError::Misaligned {
            service: service.to_string(),
            addr,
            required: core::mem::align_of::<f32>(),
        });
    }
    if !suffix.is_empty() {
        return Err(mismatch("f32 with a partial trailing element".to_string()));
    }
    Ok(floats)
}

impl<H: WireHeader> Publisher<H> {
    /// The service name.
    pub fn service(&self) -> &str {
        &self.service
    }

    /// Connects subscribers that joined since the last send and hands each its history (the
    /// service's last [`crate::QosSpec::history`] samples). A send does this by itself; a
    /// publisher with nothing to send (a lock-step stage waiting for its next input) calls it
    /// so that a restarted subscriber gets the sample it lost.
    pub fn update_connections(&self) -> Result<(), TransportError> {
        self.publisher
            .update_connections()
            .map_err(|e| ice_err(&self.service, "update connections", e))
    }

    /// The largest payload this service carries, in bytes.
    pub fn max_payload_bytes(&self) -> usize {
        self.max_payload_bytes
    }

    /// Loan a sample with `payload_bytes` of payload in shared memory. The header starts as
    /// [`WireHeader::empty`]; the payload holds unspecified bytes (zeros, or an earlier
    /// sample's data): write every byte you publish.
    pub fn loan(&self, payload_bytes: usize) -> Result<Loan<'_, H>, TransportError> {
        if payload_bytes > self.max_payload_bytes {
            return Err(TransportError::PayloadTooLarge {
                service: self.service.clone(),
                requested: payload_bytes,
                max: self.max_payload_bytes,
            });
        }
        let lines = payload_bytes.div_ceil(PAYLOAD_ALIGN).max(1);
        let uninit = self
            .publisher
            .loan_slice_uninit(lines)
            .map_err(|e| ice_err(&self.service, "loan", e))?;
        // SAFETY: the payload lies in an iceoryx2 data segment, a shared-memory object that the
        // kernel zero-fills on creation and that is only ever written through this crate as
        // plain bytes (`[u8]`/`[f32]` views, no padding), so every byte of it is initialized;
        // `[u8; 64]` is valid for every bit pattern. Its content is unspecified, as documented.
        let mut sample = unsafe { uninit.assume_init() };
        sample.user_header_mut().payload_bytes = payload_bytes as u64;
        check_aligned(&self.service, sample.payload().as_ptr() as usize)?;
        Ok(Loan {
            publisher: self,
            sample,
            payload_bytes,
        })
    }

    /// Loan, let `fill` write the header and the payload in place, and send. Returns the number
    /// of subscribers that received the sample.
    pub fn publish_with<F>(&self, payload_bytes: usize, fill: F) -> Result<usize, TransportError>
    where
        F: FnOnce(&mut H, &mut [u8]),
    {
        let mut loan = self.loan(payload_bytes)?;
        // The header is small plain data: fill a copy, then store it; the payload is written
        // where it lies.
        let mut header = H::empty();
        fill(&mut header, loan.payload_mut());
        *loan.header_mut() = header;
        loan.send()
    }
}

impl<H: WireHeader> Loan<'_, H> {
    /// The header, as written so far.
    pub fn header(&self) -> &H {
        &self.sample.user_header().header
    }

    /// The header, writable in place.
    pub fn header_mut(&mut self) -> &mut H {
        &mut self.sample.user_header_mut().header
    }

    /// The payload, in place in shared memory.
    pub fn payload(&self) -> &[u8] {
        &self.sample.payload().as_flattened()[..self.payload_bytes]
    }

    /// The payload, writable in place in shared memory.
    pub fn payload_mut(&mut self) -> &mut [u8] {
        &mut self.sample.payload_mut().as_flattened_mut()[..self.payload_bytes]
    }

    /// The payload as `f32`s, writable in place. The element type is the header's dtype for
    /// tensor headers and the service's dtype otherwise; it must be `f32`.
    pub fn payload_f32_mut(&mut self) -> Result<&mut [f32], TransportError> {
        let dtype = effective_dtype(self.publisher.dtype, self.header().dtype_tag());
        let service = self.publisher.service.clone();
        as_f32_mut(&service, dtype, self.payload_mut())
    }

    /// Send the sample and wake the subscribers. Returns the number of subscribers that
    /// received it.
    pub fn send(self) -> Result<usize, TransportError> {
        self.send_with(|| {})
    }

    /// [`Loan::send`], calling `between` after the sample is delivered and before the
    /// subscribers are woken (the hand-off benchmark's breakdown).
    pub(crate) fn send_with(self, between: impl FnOnce()) -> Result<usize, TransportError> {
        let publisher = self.publisher;
        let delivered = self
            .sample
            .send()
            .map_err(|e| ice_err(&publisher.service, "send", e))?;
        between();
        publisher
            .notifier
            .notify()
            .map_err(|e| ice_err(&publisher.service, "notify", e))?;
        Ok(delivered)
    }
}

impl<H: WireHeader> Subscriber<H> {
    /// The service name.
    pub fn service(&self) -> &str {
        &self.service
    }

    /// The next sample if one is queued, without waiting.
    pub fn try_receive(&self) -> Result<Option<Received<H>>, TransportError> {
        let Some(sample) = self
            .subscriber
            .receive()
            .map_err(|e| ice_err(&self.service, "receive", e))?
        else {
            return Ok(None);
        };
        let available = sample.payload().len() * PAYLOAD_ALIGN;
        let claimed = sample.user_header().payload_bytes;
        let payload_bytes = usize::try_from(claimed)
            .ok()
            .filter(|&n| n <= available)
            .ok_or_else(|| TransportError::CorruptSample {
                service: self.service.clone(),
                claimed,
                available,
            })?;
        check_aligned(&self.service, sample.payload().as_ptr() as usize)?;
        Ok(Some(Received {
            service: self.service.clone(),
            dtype: self.dtype,
            sample,
            payload_bytes,
        }))
    }

    /// The next sample, blocking on the service's event (no polling) for at most `timeout`.
    /// `Ok(None)` when nothing arrived in time.
    pub fn receive_timeout(
        &self,
        timeout: Duration,
    ) -> Result<Option<Received<H>>, TransportError> {
        self.receive_timeout_with(timeout, || {})
    }

    /// [`Subscriber::receive_timeout`], calling `on_wake` each time the wait on the event
    /// returns (the hand-off benchmark's breakdown).
    pub(crate) fn receive_timeout_with(
        &self,
        timeout: Duration,
        mut on_wake: impl FnMut(),
    ) -> Result<Option<Received<H>>, TransportError> {
        let watch = Stopwatch::start();
        loop {
            if let Some(sample) = self.try_receive()? {
                return Ok(Some(sample));
            }
            let left = timeout.saturating_sub(watch.elapsed());
            if left.is_zero() {
                return Ok(None);
            }
            // A notification that arrived after the receive above is still pending, so this
            // returns at once; stale notifications only cost one more turn of the loop.
            let waited = self.listener.timed_wait(|_| {}, left);
            on_wake();
            match waited {
                Ok(_) => {}
                Err(ListenerWaitError::InterruptSignal) => {
                    return Err(TransportError::Interrupted {
                        service: self.service.clone(),
                    });
                }
                Err(e) => return Err(ice_err(&self.service, "wait for event", e)),
            }
        }
    }
}

impl<H: WireHeader> Received<H> {
    /// The service it came from.
    pub fn service(&self) -> &str {
        &self.service
    }

    /// The header, read in place.
    pub fn header(&self) -> &H {
        &self.sample.user_header().header
    }

    /// The payload, read in place in shared memory.
    pub fn payload(&self) -> &[u8] {
        &self.sample.payload().as_flattened()[..self.payload_bytes]
    }

    /// The payload as `f32`s, in place. The element type is the header's dtype for tensor
    /// headers and the service's dtype otherwise; it must be `f32`.
    pub fn payload_f32(&self) -> Result<&[f32], TransportError> {
        let dtype = effective_dtype(self.dtype, self.header().dtype_tag());
        as_f32(&self.service, dtype, self.payload())
    }
}
