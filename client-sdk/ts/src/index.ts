/**
 * OpenFLAME client SDK for browsers (and Node: import "@openflame/sdk", whose Node entry adds
 * the file-backed version store). See client-sdk/ts/README.md and docs/app-guide.md.
 */
export * from "./protocol/index.js";
export { parseLocalizationResponse, checkIntrinsics, type Intrinsics, type GpsFix, type LocalizationResponse, type LocalizationRequest, type Status as LocalizationStatus } from "./protocol/localization.js";
export { Policy, isLoopback, type PolicyOptions, type Subset } from "./client/policy.js";
export { DohClient, DnsCache, DnsUnavailable, type DnsAnswer, type ResolverConfig } from "./client/doh.js";
export { HttpError, type FailureKind, type FetchLike } from "./client/http.js";
export { vioPoseRowMajor, frameSeconds, FrameError, type FrameInput, type PoseInput, type XRRigidTransformLike, type CameraAxesName } from "./client/frame.js";
export { encodeQuery, decodeMessage, base64url, type RR, type Soa, type DnsMessage } from "./client/dnswire.js";
export {
  Discoverer, manifestUrlOk, manifestUrlUnder, registryBaseUrl, serviceSummary, coverageDistance,
  type DiscoveredService, type DiscoveryResult, type Dropped, type DropReason, type DiscoveryError, type DiscoveryStage,
  type DiscoveryMethod, type DiscoverOptions, type DiscovererOptions, type RegistryPin,
} from "./client/discovery.js";
export { fanOut, buildRequest, openglToOpencv, parseRetryAfter, MAX_RETRY_AFTER_MS, type Frame, type Reply, type Target, type FanOutOptions } from "./client/fanout.js";
export { Selector, DEFAULT_QUARANTINE, type TrustScore, type QuarantineRule, type ScoreStatus, type SelectorOptions } from "./client/selector.js";
export { Stitcher, FrameGraph, type StitcherOptions } from "./client/stitcher.js";
export {
  Session, type CycleReport, type CycleStatus, type LocalizeResult, type SessionOptions, type SessionEventMap, type SessionEventDetails,
  type SessionError, type SummaryState, type WarningKind, type WaitOptions, type Listener,
} from "./client/session.js";
export { PoseBuffer, estimateTimeOffset, TimeOffsetError, type TimeOffset, type RotationStream } from "./client/timing.js";
export { IndexedDbVersionStore } from "./client/store.js";
export { configFromDict, createDiscoverer, ConfigError, type ClientConfig } from "./client/config.js";
export { createSession, type CreateSessionOptions } from "./client/create.js";
